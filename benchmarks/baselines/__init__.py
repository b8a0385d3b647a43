"""Independent baselines for pendax (NumPy/SciPy, SUNDIALS CVODE, MuJoCo).

Nothing in this package imports pendax: it is a separate implementation of
Udwadia & Koganti (2015), used to check pendax's answers and to time against it.
"""
