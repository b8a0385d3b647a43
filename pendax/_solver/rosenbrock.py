"""Linearly-implicit Rosenbrock(-Wanner) solvers on diffrax's solver API.

Implements the *W-transformed* Rosenbrock formulation of Hairer & Wanner, *Solving ODEs II*
(2nd ed.), Sect. IV.7 (cf. Eq. 7.25): with `W = I/(h γ) - J`,

    W U_i = f(t0 + c_i h, y0 + Σ_{j<i} a_ij U_j) + h d_i ∂f/∂t + Σ_{j<i} (C_ij / h) U_j,
    y1 = y0 + Σ_i b_i U_i,

where `J = ∂f/∂y(t0, y0)` and `∂f/∂t(t0, y0)` are evaluated once per step and `W` is
LU-factorised once per step. The coefficients (a, C, c, d, γ and the dense-output matrix H)
are those of OrdinaryDiffEq.jl (SciML), `lib/OrdinaryDiffEqRosenbrock/src/
rosenbrock_tableaus.jl` (`Rodas4Tableau`, `Rodas5PTableau`), with the stage structure of
`rosenbrock_perform_step.jl` and the dense output of `rosenbrock_interpolants.jl` /
`stiff_addsteps.jl`. The W-methods (`ROS34PW2`, any `J`) are in `wmethod.py`.

The state may be any PyTree of real or complex floating arrays of one precision (float16 to
float64): it is ravelled into one real vector (complex leaves as real and imaginary parts, so the
vector field need not be holomorphic), stage times stay in the time dtype, and half-precision
stage systems are factorised in float32 (LAPACK has no float16).
"""

import dataclasses
import functools
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import lineax as lx
import numpy as np

if TYPE_CHECKING:
    from typing import ClassVar as AbstractClassVar
else:
    from equinox import AbstractClassVar

__all__ = [
    "AbstractRosenbrock",
    "RosenbrockInterpolation",
    "RosenbrockTableau",
    "Rodas4",
    "Rodas5P",
    "rosenbrock_stats",
]


@dataclasses.dataclass(frozen=True, eq=False)
class RosenbrockTableau:
    """Coefficients of an `s`-stage Rosenbrock method in the W-transformed form.

    - `gamma`: diagonal coefficient γ.
    - `a` (s, s): strictly lower; stage input `u_i = y0 + Σ_j a_ij U_j`.
    - `C` (s, s): strictly lower; coupling `Σ_j C_ij U_j / h` on the right-hand side.
    - `c` (s,): stage times `t0 + c_i h`.
    - `d` (s,): coefficients of `h ∂f/∂t` (`d_i = Σ_j γ_ij`).
    - `b` (s,): `y1 = y0 + Σ_i b_i U_i`.
    - `b_error` (s,): `y1 - ŷ1 = Σ_i b_error_i U_i` (embedded method difference).
    - `H` (q, s): dense output; `k_l = Σ_i H_li U_i`, and with θ = (t - t0)/h,
      `y(θ) = (1-θ) y0 + θ (y1 + (1-θ)(k_0 + θ (k_1 + θ (... + θ k_{q-1}))))`.
      `None` only while a tableau is being built (`from_alpha_gamma`).
    - `order`, `embedded_order`: with the exact Jacobian.
    - `w_order`, `w_embedded_order`: the orders kept with *any* matrix in place of the
      Jacobian (a W-method); `None` for a method that needs the exact one.
    """

    gamma: float
    a: np.ndarray
    C: np.ndarray
    c: np.ndarray
    d: np.ndarray
    b: np.ndarray
    b_error: np.ndarray
    H: np.ndarray | None
    order: int
    embedded_order: int
    w_order: int | None = None
    w_embedded_order: int | None = None

    @property
    def num_stages(self) -> int:
        return len(self.c)

    @classmethod
    def from_alpha_gamma(cls, alpha, Gamma, b, b_hat, **orders) -> "RosenbrockTableau":
        """Build a tableau from the classical form of a Rosenbrock/W-method (Hairer & Wanner
        IV.7, Eq. 7.4: coefficients α_ij, γ_ij with γ_ii = γ, weights b and embedded b̂), by
        the transformation of Eq. 7.25: `a = α Γ⁻¹`, `C = I/γ - Γ⁻¹`, `b ← b Γ⁻¹`,
        `b_error = (b - b̂) Γ⁻¹`, `c_i = Σ_j α_ij`, `d_i = Σ_j γ_ij`.

        **Arguments:** `alpha`, `Gamma` (s, s) lower triangular; `b`, `b_hat` (s,); and the
        keyword `order`, `embedded_order`, `w_order`, `w_embedded_order`.
        """
        alpha, Gamma = np.asarray(alpha, np.float64), np.asarray(Gamma, np.float64)
        b, b_hat = np.asarray(b, np.float64), np.asarray(b_hat, np.float64)
        gamma = float(Gamma[0, 0])
        assert np.allclose(np.diag(Gamma), gamma) and not np.triu(alpha).any()
        inv = np.linalg.inv(Gamma)

        def snap(x):  # exact zeros stay zero (no stage term for them)
            return np.where(np.abs(x) < 1e-14, 0.0, x)

        return cls(
            gamma=gamma, a=snap(np.tril(alpha @ inv, -1)),
            C=snap(np.tril(np.eye(len(b)) / gamma - inv, -1)), c=snap(alpha.sum(1)),
            d=snap(Gamma.sum(1)), b=snap(b @ inv), b_error=snap((b - b_hat) @ inv), H=None,
            **orders,
        )  # fmt: skip


def _stiffly_accurate_tableau(*, gamma, a_rows, C_rows, c_inner, d_inner, H, order, embedded):
    """Build a Rodas-type tableau from the OrdinaryDiffEq coefficient listing.

    `a_rows` are the rows a_2..a_m of the explicit stage inputs (row m evaluated at c = 1).
    The remaining stages follow the stiffly accurate pattern of OrdinaryDiffEq's
    `perform_step!`: `u_{i+1} = u_i + U_i` (at t0 + h), and `y1 = u_s + U_s`, so the
    embedded solution is `u_s` and the error estimate is `U_s`.
    """
    s = len(C_rows) + 1
    a = np.zeros((s, s))
    for i, row in enumerate(a_rows, start=1):
        a[i, : len(row)] = row
    m = len(a_rows)  # index of the last "explicit" stage input row
    for i in range(m + 1, s):
        a[i] = a[i - 1]
        a[i, i - 1] = 1.0
    C = np.zeros((s, s))
    for i, row in enumerate(C_rows, start=1):
        C[i, : len(row)] = row
    c = np.ones(s)
    c[0] = 0.0
    c[1 : 1 + len(c_inner)] = c_inner
    d = np.zeros(s)
    d[: len(d_inner)] = d_inner
    b = a[s - 1].copy()
    b[s - 1] = 1.0
    b_error = np.zeros(s)
    b_error[s - 1] = 1.0
    H = np.asarray(H, dtype=np.float64)
    assert H.shape[1] == s
    return RosenbrockTableau(
        gamma=gamma, a=a, C=C, c=c, d=d, b=b, b_error=b_error, H=H,
        order=order, embedded_order=embedded,
    )  # fmt: skip


# Steinebach (2023), BIT Numer. Math. 63:27; coefficients as in OrdinaryDiffEq.jl
# `Rodas5PTableau` (lib/OrdinaryDiffEqRosenbrock/src/rosenbrock_tableaus.jl).
_RODAS5P = _stiffly_accurate_tableau(
    gamma=0.21193756319429014,
    a_rows=[
        [3.0],
        [2.849394379747939, 0.45842242204463923],
        [-6.954028509809101, 2.489845061869568, -10.358996098473584],
        [2.8029986275628964, 0.5072464736228206, -0.3988312541770524, -0.04721187230404641],
        [-7.502846399306121, 2.561846144803919, -11.627539656261098,
         -0.18268767659942256, 0.030198172008377946],
    ],
    C_rows=[
        [-14.155112264123755],
        [-17.97296035885952, -2.859693295451294],
        [147.12150275711716, -1.41221402718213, 71.68940251302358],
        [165.43517024871676, -0.4592823456491126, 42.90938336958603, -5.961986721573306],
        [24.854864614690072, -3.0009227002832186, 47.4931110020768, 5.5814197821558125,
         -0.6610691825249471],
        [30.91273214028599, -3.1208243349937974, 77.79954646070892, 34.28646028294783,
         -19.097331116725623, -28.087943162872662],
        [37.80277123390563, -3.2571969029072276, 112.26918849496327, 66.9347231244047,
         -40.06618937091002, -54.66780262877968, -9.48861652309627],
    ],
    c_inner=[0.6358126895828704, 0.4095798393397535, 0.9769306725060716, 0.4288403609558664],
    d_inner=[0.21193756319429014, -0.42387512638858027, -0.3384627126235924,
             1.8046452872882734, 2.325825639765069],
    H=[
        [25.948786856663858, -2.5579724845846235, 10.433815404888879, -2.3679251022685204,
         0.524948541321073, 1.1241088310450404, 0.4272876194431874, -0.17202221070155493],
        [-9.91568850695171, -0.9689944594115154, 3.0438037242978453, -24.495224566215796,
         20.176138334709044, 15.98066361424651, -6.789040303419874, -6.710236069923372],
        [11.419903575922262, 2.8879645146136994, 72.92137995996029, 80.12511834622643,
         -52.072871366152654, -59.78993625266729, -0.15582684282751913, 4.883087185713722],
    ],
    order=5,
    embedded=4,
)  # fmt: skip

# Hairer & Wanner RODAS (order 4(3)); coefficients as in OrdinaryDiffEq.jl `Rodas4Tableau`.
_RODAS4 = _stiffly_accurate_tableau(
    gamma=0.25,
    a_rows=[
        [1.544],
        [0.9466785280815826, 0.2557011698983284],
        [3.314825187068521, 2.896124015972201, 0.9986419139977817],
        [1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950],
    ],
    C_rows=[
        [-5.6688],
        [-2.430093356833875, -0.2063599157091915],
        [-0.1073529058151375, -9.594562251023355, -20.47028614809616],
        [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160],
        [8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136,
         -6.058818238834054],
    ],
    c_inner=[0.386, 0.21, 0.63],
    d_inner=[0.25, -0.1043, 0.1035, -0.03620000000000023],
    H=[
        [10.12623508344586, -7.487995877610167, -34.80091861555747, -7.992771707568823,
         1.025137723295662, 0.0],
        [-0.6762803392801253, 6.087714651680015, 16.43084320892478, 24.76722511418386,
         -6.594389125716872, 0.0],
    ],
    order=4,
    embedded=3,
)  # fmt: skip


# --- the state as one real vector -------------------------------------------------------------


def _step_setup(terms, t0, t1, y0):
    """What every Rosenbrock/W step starts from: the control, the ravelled state (its
    unravel and whether it was complex), and t0, t1 and h = t1 - t0 in the times' dtype."""
    control = terms.contr(t0, t1)
    x0, unravel, is_complex = _ravel(y0)
    with jax.numpy_dtype_promotion("standard"):
        tdtype = jnp.result_type(t0, t1)
    t0 = jnp.asarray(t0, dtype=tdtype)
    t1 = jnp.asarray(t1, dtype=tdtype)
    return control, x0, unravel, is_complex, t0, t1, t1 - t0


def _time_local(terms):
    """`(prefetch, local)` for a vector field that reads fixed functions of time (pendax's
    `TrackingErrorLoop`: `time_data(t)`, and `at_data(data)`, the field with those values
    given), else `(None, None)`: `prefetch(ts)` reads them at the times `ts` (vmapped) and
    `local(data)` is `terms` with that field. A reverse pass through a `lax.scan` that reads a
    large array (a nominal run's dense output) rebuilds the array's whole cotangent at every
    step; read before the stage scan, its cotangent is updated in place (docs/tuning.md)."""
    wrapped = hasattr(terms, "term") and hasattr(terms, "direction")  # diffrax's WrapTerm
    vf = getattr(terms.term if wrapped else terms, "vector_field", None)
    if not (hasattr(vf, "time_data") and hasattr(vf, "at_data")):
        return None, None
    direction = terms.direction if wrapped else 1
    where = (lambda tm: tm.term.vector_field) if wrapped else (lambda tm: tm.vector_field)
    prefetch = lambda ts: jax.vmap(vf.time_data)(ts * direction)
    return prefetch, lambda data: eqx.tree_at(where, terms, vf.at_data(data))


def _ravel(tree):
    """Ravel a PyTree of floating arrays into one real vector: `(x, unravel, is_complex)`.

    All leaves are cast to their common dtype; complex leaves contribute their real parts and
    then their imaginary parts (`x = [Re z, Im z]`), so a complex ODE becomes the equivalent real
    one (the Jacobian is then the real 2n × 2n one: no holomorphy needed). `unravel` casts each
    leaf back to its own dtype and shape. For a real single-dtype state this is exactly
    `jax.flatten_util.ravel_pytree`.
    """
    leaves, treedef = jtu.tree_flatten(tree)
    if not leaves:
        raise ValueError("Rosenbrock solvers need a non-empty state.")
    dtypes = [jnp.result_type(x) for x in leaves]
    with jax.numpy_dtype_promotion("standard"):
        dtype = jnp.result_type(*dtypes)
    if not jnp.issubdtype(dtype, jnp.inexact):
        raise ValueError(f"Rosenbrock solvers need a floating state, got dtype {dtype}.")
    shapes = [jnp.shape(x) for x in leaves]
    sizes = [int(np.prod(s)) for s in shapes]
    flat = [jnp.ravel(x).astype(dtype) for x in leaves]
    z = flat[0] if len(flat) == 1 else jnp.concatenate(flat)
    is_complex = jnp.issubdtype(dtype, jnp.complexfloating)
    x = jnp.concatenate([z.real, z.imag]) if is_complex else z
    split = np.cumsum(sizes)[:-1].tolist()
    size = int(sum(sizes))

    def unravel(v):
        zz = jax.lax.complex(v[:size], v[size:]) if is_complex else v
        parts = jnp.split(zz, split) if split else [zz]
        out = []
        for p, shape, dt in zip(parts, shapes, dtypes, strict=True):
            if is_complex and not jnp.issubdtype(dt, jnp.complexfloating):
                p = p.real
            out.append(p.reshape(shape).astype(dt))
        return jtu.tree_unflatten(treedef, out)

    return x, unravel, is_complex


def _ravel_like(tree, dtype, is_complex):
    """Ravel `tree` (a vector field's output, structured like the state) as `_ravel` does."""
    if is_complex:
        with jax.numpy_dtype_promotion("standard"):
            full = jnp.result_type(dtype, jnp.complex64)
    else:
        full = dtype
    flat = [jnp.ravel(x).astype(full) for x in jtu.tree_leaves(tree)]
    z = flat[0] if len(flat) == 1 else jnp.concatenate(flat)
    return jnp.concatenate([z.real, z.imag]).astype(dtype) if is_complex else z.astype(dtype)


def _linsolve_dtype(dtype):
    """LAPACK has no half precision: factorise float16/bfloat16 stage systems in float32."""
    return jnp.dtype(jnp.float32) if jnp.finfo(dtype).bits < 32 else jnp.dtype(dtype)


def _warn_precision(y0, solver_name):
    """Warn, once per trace, when the state is below float64 (`init` sees no tolerances)."""
    leaves = jtu.tree_leaves(y0)
    if not leaves:
        return
    with jax.numpy_dtype_promotion("standard"):
        dtype = jnp.result_type(*[jnp.result_type(x) for x in leaves])
    if not jnp.issubdtype(dtype, jnp.inexact):
        return
    finfo = jnp.finfo(dtype)
    if finfo.bits >= 64:
        return
    eps = float(finfo.eps)
    warnings.warn(
        f"{solver_name} with a {finfo.dtype} state (eps = {eps:.1e}): rounding in the stage "
        f"solves and in the error estimate limits what the step-size controller can achieve; "
        f"tolerances below about 100 eps ({100 * eps:.0e}) cannot be met (stiff problems, "
        f"where the stage systems' condition number ~ hγ‖J‖ multiplies eps, need looser "
        f"ones) and the step size may collapse. Use float64 (jax_enable_x64) for tight "
        f"tolerances or strongly stiff problems.",
        stacklevel=4,
    )


def _linear_rescale(t0, t, t1):
    """(t - t0) / (t1 - t0), returning 0 (with zero gradients) when t0 == t1."""
    cond = t0 == t1
    return jnp.where(cond, 0, t - t0) / jnp.where(cond, 1, t1 - t0)


class RosenbrockInterpolation(diffrax.AbstractLocalInterpolation):
    """Continuous extension of a Rosenbrock step (Hairer–Wanner / OrdinaryDiffEq form).

    With θ = (t - t0)/(t1 - t0) and `k` holding the `q` stage combinations `H U`:
    `y(θ) = (1-θ) y0 + θ (y1 + (1-θ)(k_0 + θ (k_1 + ... + θ k_{q-1})))` (`q = 1` for the
    W-method `ROS34PW2`).

    `evaluate` returns its value through `jax.lax.optimization_barrier`, so that under `jit`
    every consumer of y(t) sees the same rounding (see the comment there).
    """

    t0: Any
    t1: Any
    y0: Any
    y1: Any
    k: Any  # PyTree like y with a leading axis of length q.

    def evaluate(self, t0, t1=None, left: bool = True):
        del left
        if t1 is not None:
            return jtu.tree_map(lambda a, b: a - b, self.evaluate(t1), self.evaluate(t0))
        th = _linear_rescale(self.t0, t0, self.t1)

        def _eval(y0, y1, k):
            th_ = jnp.asarray(th, dtype=jnp.result_type(y0))
            inner = k[-1]
            for j in range(k.shape[0] - 2, -1, -1):
                inner = k[j] + th_ * inner
            return (1 - th_) * y0 + th_ * (y1 + (1 - th_) * inner)

        # The barrier makes XLA compute y(θ) (and, under a JVP, dy/dθ) once and hand the same
        # bits to every consumer. Without it XLA fuses the polynomial into each consumer and
        # recomputes it there, and XLA:CPU contracts `(1-θ) y0 + θ (...)` into a fused
        # multiply-add on a different product in different fusions (values 1 ulp apart). JAX's
        # JVP of `jnp.max`/`jnp.min` finds the maximiser by `operand == max(operand)` on such a
        # recomputed operand: no element matched, the tangent was 0/0 = NaN (at 71 of 401
        # points of a Rodas5P step), and a Newton event root find stalled on it (issue 21;
        # tests/test_events.py).
        return jax.lax.optimization_barrier(jtu.tree_map(_eval, self.y0, self.y1, self.k))


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _implicit_solve(compute, w, r, factors):
    """`x = W⁻¹ r` by `compute(factors, r)` (`factors`: W's factorisation), differentiated
    implicitly, `dx = W⁻¹(dr - dW x)`, so no derivative of the factorisation is taken."""
    return compute(factors, r)


@_implicit_solve.defjvp
def _implicit_solve_jvp(compute, primals, tangents):
    w, r, factors = primals
    dw, dr, _ = tangents
    x = compute(factors, r)
    return x, compute(factors, dr - dw @ x)


class AbstractRosenbrock(diffrax.AbstractAdaptiveSolver):
    r"""Generic linearly-implicit Rosenbrock method with an exact Jacobian.

    Per step: one `jax.jacfwd` of the vector field w.r.t. the (ravelled) state at fixed $t$
    and one JVP in $t$ for $\partial f/\partial t$ (so parts that depend on $t$ alone, such as
    an interpolated reference trajectory, are differentiated once, not $n + 1$ times); one
    factorisation (`linear_solver.init`) of $I/\gamma - hJ$ reused by all stages; and `s`
    right-hand-side evaluations (`s` = number of stages; the first one is the primal of the
    Jacobian pass). The error estimate is the difference to the embedded method. Non-finite
    stage values give `y_error = inf` (the adaptive controller rejects the step) and
    `RESULTS.singular` (reported only if the step is kept, e.g. with constant steps).

    Only ODEs (`diffrax.ODETerm`, or any term whose `vf_prod` is linear in a scalar `dt`) are
    supported; `y` may be any PyTree of real or complex floating arrays (float16 to float64).
    Below float64 `init` warns that tight tolerances are out of reach.

    **Arguments:**

    - `linear_solver`: a `lineax.AbstractLinearSolver` for the stage systems
      $(I/\gamma - hJ)U_i = r_i$, as for diffrax's implicit solvers. It is initialised (the
      factorisation) once per step and reused by every stage; default `lineax.LU()` (LAPACK
      `getrf`/`getrs`, batched by `vmap`).
    """

    tableau: AbstractClassVar[RosenbrockTableau]
    linear_solver: lx.AbstractLinearSolver = lx.LU()
    term_structure: ClassVar = diffrax.AbstractTerm
    interpolation_cls: ClassVar[Callable[..., RosenbrockInterpolation]] = RosenbrockInterpolation

    def order(self, terms):
        del terms
        return self.tableau.order

    def error_order(self, terms):
        del terms
        return self.tableau.embedded_order + 1

    def init(self, terms, t0, t1, y0, args):
        del terms, t0, t1, args
        _warn_precision(y0, type(self).__name__)
        return None

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def _solver_for(self, w, x0):
        """Factorise `w` once (in `_linsolve_dtype`) and return `solve(r)` in x0's dtype."""
        dtype = x0.dtype
        lin_dtype = _linsolve_dtype(dtype)
        if lin_dtype != dtype:
            w, x0 = w.astype(lin_dtype), x0.astype(lin_dtype)
        # `init` factorises once per step and `compute` solves each stage. The factorisation is
        # not differentiated: a derivative of a stage solve is the implicit rule
        # dx = W⁻¹(dr - dW x) on the same factors (`_implicit_solve`), since differentiating
        # the LU itself takes matrix triangular solves, 40-100x a step on CPU (jaxlib 0.12).
        w_fixed = jax.lax.stop_gradient(w)
        operator = lx.PyTreeLinearOperator(w_fixed, jax.eval_shape(lambda: x0))
        dyn, static = eqx.partition(self.linear_solver.init(operator, options={}), eqx.is_array)

        def compute(factors, r):
            state = eqx.combine(factors, static)
            return self.linear_solver.compute(state, r, {})[0]

        def solve(r):
            return _implicit_solve(compute, w, r.astype(lin_dtype), dyn).astype(dtype)

        return solve

    def _stages(self, tab, solve, g, t0, h_t, h, x0, g0, g_t, prefetch=None):
        """The `s` stage solves of the W-transformed scheme, multiplied through by h:
        `(I/γ - h J) U_i = g(t0 + c_i h, x0 + Σ_j a_ij U_j) + h d_i g_t + Σ_j C_ij U_j` with
        `g = h f`, `g_t = h ∂f/∂t`; returns `(K (s, n), y1, y1 - ŷ1)`.

        Stages 2..s are one `lax.scan` over the tableau's rows (`K` holds the stages solved so
        far, zeros after them), so the vector field is traced and compiled once per step, not
        `s - 1` times. The step agrees with the written-out one to round-off, not bit for bit
        (XLA fuses the two programs differently; `benchmarks/_unrolled_stages.py`, compile
        times and run time of both in `benchmarks/bench_compile.py`). With `prefetch`
        (`_time_local`), what the field reads at the stage times alone is read before the
        scan and handed to `g` as its `data`."""
        dtype = x0.dtype
        a, C, d = (jnp.asarray(x, dtype) for x in (tab.a, tab.C, tab.d))
        c = jnp.asarray(tab.c, jnp.result_type(t0))
        K = jnp.zeros((tab.num_stages, x0.shape[0]), dtype)
        K = K.at[0].set(solve(g0 + (d[0] * h) * g_t))

        ts = t0 + c[1:] * h_t
        data = None if prefetch is None else prefetch(ts)

        def stage(K, x):
            i, t, data_i = x
            # sums term by term (a zero coefficient adds an exact 0), not as `a[i] @ K`: no
            # dot product whose summation XLA may choose by the batch size under `vmap`
            ui = x0
            for j in range(tab.num_stages - 1):
                ui = ui + a[i, j] * K[j]
            rhs = g(t, ui, data_i) + (d[i] * h) * g_t
            for j in range(tab.num_stages - 1):
                rhs = rhs + C[i, j] * K[j]
            return K.at[i].set(solve(rhs)), None

        K, _ = jax.lax.scan(stage, K, (jnp.arange(1, tab.num_stages), ts, data))
        y1 = x0 + jnp.asarray(tab.b, dtype) @ K
        err = jnp.asarray(tab.b_error, dtype) @ K
        return K, y1, err

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        del solver_state, made_jump
        tab = self.tableau
        control, x0, unravel, is_complex, t0, t1, h_t = _step_setup(terms, t0, t1, y0)
        dtype = x0.dtype
        n = x0.shape[0]
        h = h_t.astype(dtype)

        # g(t, y) = f(t, y) * h (via vf_prod, so that wrapped/reversed terms work). The
        # W-transformed scheme multiplied through by h reads
        #   (I/γ - ∂g/∂y) U_i = g(t_i, u_i) + h d_i ∂g/∂t + Σ_j C_ij U_j.
        prefetch, local = _time_local(terms)

        def g(t, y_flat, data=None):
            tm = terms if data is None else local(data)
            out = tm.vf_prod(t, unravel(y_flat), args, control)
            return _ravel_like(out, dtype, is_complex)

        # ∂g/∂t by one JVP and ∂g/∂y by jacfwd at fixed t: terms that depend on t only (the
        # interpolated nominal state of a sweep's error dynamics) then get one tangent, not
        # n + 1; XLA merges the two primal evaluations.
        g0, g_t = jax.jvp(lambda t: g(t, x0), (t0,), (jnp.ones_like(t0),))
        g_y = jax.jacfwd(lambda y: g(t0, y))(x0)
        w = jnp.eye(n, dtype=dtype) / tab.gamma - g_y
        solve = self._solver_for(w, x0)
        K, y1_flat, err_flat = self._stages(tab, solve, g, t0, h_t, h, x0, g0, g_t, prefetch)
        k_dense = jnp.asarray(tab.H, dtype) @ K  # (q, n)

        finite = jnp.all(jnp.isfinite(K))
        err_flat = jnp.where(finite, err_flat, jnp.inf)
        result = diffrax.RESULTS.where(finite, diffrax.RESULTS.successful, diffrax.RESULTS.singular)

        y1 = unravel(y1_flat)
        y_error = unravel(err_flat)
        dense_info = dict(y0=y0, y1=y1, k=jax.vmap(unravel)(k_dense))
        return y1, y_error, dense_info, None, result

    def work_stats(self, sol: diffrax.Solution) -> dict[str, Any]:
        """The counters of `rosenbrock_stats` for a solve made with this solver."""
        stats = sol.stats
        steps = stats["num_steps"]
        return dict(
            steps=steps,
            steps_accepted=stats["num_accepted_steps"],
            steps_rejected=stats["num_rejected_steps"],
            rhs_evaluations=self.tableau.num_stages * steps,
            jacobian_evaluations=steps,
            lu_factorisations=steps,
        )


class Rodas5P(AbstractRosenbrock):
    r"""Rodas5P: 8-stage, order 5(4), L-stable, stiffly accurate Rosenbrock method with an
    order-4 dense output.

    G. Steinebach, "Construction of Rosenbrock–Wanner method Rodas5P and numerical
    benchmarks within the Julia Differential Equations package", *BIT Numer. Math.* 63, 27
    (2023). Coefficients (W-transformed form, Hairer–Wanner IV.7 Eq. 7.25) and dense-output
    matrix from OrdinaryDiffEq.jl, `lib/OrdinaryDiffEqRosenbrock/src/rosenbrock_tableaus.jl`
    (`Rodas5PTableau`).

    Cost per step: 8 RHS evaluations, one Jacobian (`jax.jacfwd`, plus ∂f/∂t by one JVP), one
    LU factorisation, 8 triangular solves.
    """

    tableau: ClassVar[RosenbrockTableau] = _RODAS5P


class Rodas4(AbstractRosenbrock):
    r"""Rodas4: 6-stage, order 4(3), L-stable, stiffly accurate Rosenbrock method (Hairer &
    Wanner's code RODAS, *Solving ODEs II*) with an order-3 dense output.

    Coefficients and dense-output matrix from OrdinaryDiffEq.jl,
    `lib/OrdinaryDiffEqRosenbrock/src/rosenbrock_tableaus.jl` (`Rodas4Tableau`).

    Cost per step: 6 RHS evaluations, one Jacobian, one LU factorisation, 6 triangular
    solves.
    """

    tableau: ClassVar[RosenbrockTableau] = _RODAS4


def rosenbrock_stats(solver: AbstractRosenbrock, sol: diffrax.Solution) -> dict[str, Any]:
    """Work counters of a `diffeqsolve` made with a Rosenbrock solver.

    For `Rodas5P`/`Rodas4`, every attempted step (accepted or rejected) costs exactly `s` RHS
    evaluations (`s = solver.tableau.num_stages`: 8 for Rodas5P, 6 for Rodas4), one Jacobian
    (a `jax.jacfwd` with `n` tangents and a JVP in t for ∂f/∂t) and one LU factorisation, so
    all counts follow from `sol.stats`. A W-method (`ROS34PW2`) reuses Jacobians: its
    Jacobian count (and with it the RHS count) is read from the solver state, so solve with
    `diffrax.SaveAt(..., solver_state=True)` (see `AbstractWMethod.work_stats`). With
    diffrax 0.7.2, `dt0=None` adds no evaluation to pick the first step (measured with a
    counting vector field: `tests/test_rosenbrock.py`).

    Returns a dict with `steps`, `steps_accepted`, `steps_rejected`, `rhs_evaluations`,
    `jacobian_evaluations`, `lu_factorisations` (JAX/NumPy integers, batched under `vmap`).
    """
    return solver.work_stats(sol)
