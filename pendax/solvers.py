"""Stiff ODE solvers for [diffrax](https://docs.kidger.site/diffrax/), usable on their own.

Linearly-implicit Rosenbrock methods: no Newton iterations, one LU factorisation per step, the
Jacobian by `jax.jacfwd`. Drop-in `diffrax.AbstractAdaptiveSolver`s for any ODE
`diffrax.ODETerm(f)` whose state is a PyTree of real or complex floating arrays (float16 to
float64), compatible with `jit`, `vmap`, `grad` (`RecursiveCheckpointAdjoint`, `ForwardMode`),
`SaveAt(ts=..., steps=..., dense=...)`, events and progress meters.

- `Rodas5P` (order 5(4), Steinebach 2023) and `Rodas4` (order 4(3), Hairer & Wanner): exact
  Jacobian every step; stiffly accurate, L-stable, stiff-aware dense output. The default choice
  for tight tolerances.
- `ROS34PW2` (order 3(2), Rang & Angermann 2005): a **W-method**, correct with any Jacobian
  approximation, so it reuses Jacobians across steps (policy and counters: `AbstractWMethod`).
  Worth it when the Jacobian dominates the cost and tolerances are moderate.
- `rosenbrock_stats(solver, sol)`: steps, RHS and Jacobian evaluations, LU factorisations.
- `MonitoredSteps(controller, monitor, limit)`: any adaptive step control, with steps also
  limited so that a monitored scalar `monitor(t, y, args)` changes by at most `limit` over
  each one (to resolve a sharp feature for derivatives, not only for the state).
- `QuantizedSteps(controller, levels=8)`: any adaptive step control, with every step rounded
  down to one of `levels` sizes per octave (`quantize_step`), so that programs that round
  differently (jit or not, forward or reverse mode) take the same steps, bit for bit.
- `RosenbrockTableau`, `RosenbrockInterpolation`, `AbstractRosenbrock`, `AbstractWMethod`,
  `WState`: to define new methods from their coefficients.

Importing this module imports `pendax`, which enables JAX's float64 mode (`jax_enable_x64`).

```python
import diffrax, jax.numpy as jnp
from pendax.solvers import ROS34PW2, rosenbrock_stats

def robertson(t, y, args):
    return jnp.stack([-0.04 * y[0] + 1e4 * y[1] * y[2],
                      0.04 * y[0] - 1e4 * y[1] * y[2] - 3e7 * y[1] ** 2, 3e7 * y[1] ** 2])

solver = ROS34PW2()
sol = diffrax.diffeqsolve(diffrax.ODETerm(robertson), solver, 0.0, 1e5, 1e-6,
                          jnp.array([1.0, 0.0, 0.0]),
                          stepsize_controller=diffrax.PIDController(rtol=1e-6, atol=1e-10),
                          saveat=diffrax.SaveAt(t1=True, solver_state=True))
print(sol.ys[-1], rosenbrock_stats(solver, sol))
```
"""

from ._solver import *  # noqa: F403 - the names of `pendax._solver.__all__`
from ._solver import __all__ as __all__
