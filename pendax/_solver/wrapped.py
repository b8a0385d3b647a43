"""A step-size controller that wraps another one and passes its tolerances and norm through."""

from __future__ import annotations

import diffrax
import equinox as eqx


class AbstractWrappedController(diffrax.AbstractAdaptiveStepSizeController):
    """An adaptive `controller` whose `rtol`, `atol`, `norm`, `wrap` and `init` are passed
    through; a subclass changes `adapt_step_size` (`MonitoredSteps`, `QuantizedSteps`)."""

    controller: eqx.AbstractVar[diffrax.AbstractAdaptiveStepSizeController]

    @property
    def rtol(self):
        return self.controller.rtol

    @property
    def atol(self):
        return self.controller.atol

    @property
    def norm(self):
        return self.controller.norm

    def wrap(self, direction):
        return eqx.tree_at(lambda s: s.controller, self, self.controller.wrap(direction))

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        return self.controller.init(terms, t0, t1, y0, dt0, args, func, error_order)
