"""The controller protocol of the vmapped evaluator, and the affine controllers.

A controller is flown at every node k = 0..N-1 of a flight: from the state x_k observed there
and the memory it carried from node k - 1, it gives the force ramp of interval k (the force at
the interval's start and at its end, N; the simulator clips both to the actuator limits and
ramps linearly between them) and the memory for node k + 1 (optax's `init` / `update` shape):

    memory_0 = controller.init(x_0)
    (u_start_k, u_end_k), memory_k+1 = controller.step(k, x_k, memory_k, ref)

`ref` is the `jaxscp.montecarlo.rollout.Reference` of the flight (the nominal `ref.x_nom`
(N + 1, 6), `ref.u_nom` (N + 1, 3), the goal `ref.x_final`). Both methods are pure JAX on one
sample: `jaxscp.evaluate` vmaps them over the samples. A controller is a frozen dataclass;
its float and array fields are traced (a new gain compiles nothing), the others (ints,
strings) are compiled in.

The affine controllers (open loop, LQR, a funnel's feedback) share one law and one sign
convention, u = u_nom - K_k (x_k - x_nom_k), the correction held over interval k, and fly on
the evaluator's fast path (`as_policy`).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import jax

    from jaxscp.config import Scenario
    from jaxscp.lqr import LqrConfig
    from jaxscp.montecarlo.rollout import Reference


class Controller:
    """Base of controllers flown by `jaxscp.evaluate` (see the module docstring)."""

    def init(self, x0: jax.Array) -> Any:
        """The memory at node 0 from the initial state (6,); none by default."""
        return ()

    def step(
        self, k: jax.Array, x: jax.Array, memory: Any, ref: Reference
    ) -> tuple[tuple[jax.Array, jax.Array], Any]:
        """((u_start (3,), u_end (3,)) of interval k, N; the memory for node k + 1)."""
        raise NotImplementedError


@dataclasses.dataclass(frozen=True)
class Affine(Controller):
    """u_start = u_nom_k - K_k eta_k, u_end = u_nom_{k+1} - K_k eta_k, eta_k = x_k - x_nom_k."""

    K: Any  # (N, 3, 6), N per (m, m/s)

    def step(self, k, x, memory, ref):
        du = -self.K[k] @ (x - ref.x_nom[k])
        return (ref.u_nom[k] + du, ref.u_nom[k + 1] + du), memory

    @classmethod
    def open_loop(cls, scenario: Scenario) -> Affine:
        """The nominal's forces, no feedback (K = 0)."""
        return cls(K=np.zeros((scenario.n_intervals, 3, 6)))

    @classmethod
    def lqr(cls, scenario: Scenario, config: LqrConfig | None = None) -> Affine:
        """LQR about the nominal: the backward Riccati recursion of the deviation dynamics
        (`jaxscp.lqr.tracking_gains`), weights `config` (LqrConfig's defaults if None)."""
        from jaxscp.lqr import LqrConfig, tracking_gains

        return cls(K=tracking_gains(scenario, config or LqrConfig()))

    @classmethod
    def funnel(cls, gains: Any) -> Affine:
        """A funnel's feedback from its gains G (N, 3, 6), u = u_nom + G eta (K = -G)."""
        return cls(K=-np.asarray(gains))

    def as_policy(self, dtype: Any) -> Any:
        """The same law on the evaluator's fast path (`rollout.LinearFeedback`, G = -K)."""
        import jax.numpy as jnp

        from jaxscp.montecarlo.rollout import LinearFeedback

        return LinearFeedback(gains=-jnp.asarray(self.K, dtype))
