"""Adversarial search: projected gradient ascent through the rollout with `jax.grad`.

The wind is free at sub-step resolution inside the bound ||w||_2 <= w_max (on the study's wind
axes); for funnel checks the initial deviation is free inside E_0 as well. Many starts are
searched at once (vmap); the best point seen at any step is kept.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from jaxscp.montecarlo.rollout import Plant, Policy, Reference, boundary_deviations, fly
from jaxscp.wind import WindSpec, sample_wind

Objective = Literal["penetration", "ratio"]


@dataclasses.dataclass(frozen=True, kw_only=True)
class WorstCase:
    """The worst flight found."""

    value: float  # objective: -min clearance (m) or the containment ratio
    min_clearance: float  # m, of that flight
    ratio_max: float  # of that flight, max over k >= 1 (0 without a funnel)
    wind: np.ndarray  # (N, S, 3)
    eta0: np.ndarray  # (6,)
    evaluations: int  # gradient evaluations spent


def _project_wind(w: jax.Array, mask: jax.Array, w_max: jax.Array) -> jax.Array:
    w = w * mask
    norm = jnp.linalg.norm(w, axis=-1, keepdims=True)
    return w * jnp.minimum(1.0, w_max / jnp.maximum(norm, 1e-300))


def _project_eta(eta: jax.Array, q_inv0: jax.Array, c0: jax.Array) -> jax.Array:
    r = c0 * eta @ q_inv0 @ eta
    return eta / jnp.sqrt(jnp.maximum(r, 1.0))


@jax.jit
def _step(plant, ref, policy, w, eta, step, mask, w_max, ratio):
    """One projected ascent step for every start. The objective is a traced flag (`ratio`:
    the containment ratio with eta0 free in E_0; else penetration, eta0 fixed), so one
    compilation serves every strategy and both objectives."""

    def value(w1, eta1):
        m = fly(plant, ref, policy, w1, eta1, with_ratio=True)
        return jnp.where(ratio, m.ratio_max_after_start, -m.min_clearance_path), m

    grad = jax.vmap(jax.value_and_grad(value, argnums=(0, 1), has_aux=True))
    (v, m), (gw, geta) = grad(w, eta)
    gw = gw * mask  # the ascent direction within the wind axes, then normalised
    gnorm = jnp.linalg.norm(gw, axis=-1, keepdims=True)
    w_next = _project_wind(w + step * w_max * gw / jnp.maximum(gnorm, 1e-300), mask, w_max)
    q_inv0 = jnp.where(ratio, ref.q_inv[0], jnp.eye(6, dtype=w.dtype))  # no funnel: unused
    c0 = jnp.where(ratio, ref.c[0], 1.0)
    qg = geta @ jnp.linalg.inv(q_inv0)
    scale = jnp.sqrt(jnp.maximum(jnp.sum(qg * geta, axis=-1, keepdims=True), 1e-300))
    moved = jax.vmap(_project_eta, in_axes=(0, None, None))(
        eta + step * qg / scale / jnp.sqrt(c0), q_inv0, c0
    )
    eta_next = jnp.where(ratio, moved, eta)
    return w_next, eta_next, v, m.min_clearance_path, m.ratio_max_after_start


def search(
    plant: Plant,
    ref: Reference,
    policy: Policy,
    spec: WindSpec,
    key: jax.Array,
    n_starts: int,
    n_steps: int,
    objective: Objective,
) -> WorstCase:
    """Projected gradient ascent from `n_starts` random starts (constant winds on the bound;
    initial deviations on the boundary of E_0 for `ratio`)."""
    dtype = ref.x_nom.dtype
    kw, ke = jax.random.split(key)
    idx = jnp.arange(n_starts)
    # Starts: constant winds on the bound (random directions); noisy sub-step starts stall.
    w = sample_wind(kw, idx, "constant", dataclasses.replace(spec, extreme_fraction=1.0), dtype)
    w = jnp.broadcast_to(w, (n_starts, spec.n_intervals, spec.n_substeps, 3))
    free_eta = objective == "ratio"
    if free_eta:
        q0 = jnp.linalg.inv(ref.q_inv[0])
        eta = boundary_deviations(ke, idx, q0, ref.c[0], 1.0)
    else:
        eta = jnp.zeros((n_starts, 6), dtype)
    mask = jnp.zeros(3, dtype).at[jnp.array(spec.axes)].set(1.0)
    w_max = jnp.asarray(spec.w_max, dtype)
    best = None
    for i in range(n_steps + 1):
        step = jnp.asarray(0.5 * (0.05 / 0.5) ** (i / max(n_steps, 1)), dtype)
        w_next, eta_next, v, clear, ratio = _step(
            plant, ref, policy, w, eta, step, mask, w_max, jnp.asarray(free_eta)
        )
        v = np.asarray(v)
        j = int(np.argmax(v))
        if best is None or v[j] > best.value:
            best = WorstCase(
                value=float(v[j]),
                min_clearance=float(clear[j]),
                ratio_max=float(ratio[j]),
                wind=np.asarray(w[j]),
                eta0=np.asarray(eta[j]),
                evaluations=n_starts * (n_steps + 1),
            )
        w, eta = w_next, eta_next
    return best
