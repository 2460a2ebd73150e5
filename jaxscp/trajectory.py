"""Trajectories as JAX pytrees and their CSV form."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from jaxscp.deferred import pytree

if TYPE_CHECKING:
    import jax

STATE_COLUMNS = ("px", "py", "pz", "vx", "vy", "vz")
CONTROL_COLUMNS = ("ux", "uy", "uz")
COLUMNS = ("t", *STATE_COLUMNS, *CONTROL_COLUMNS)


@pytree  # registered with jax.tree_util once JAX is imported
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """States and FOH controls at the nodes."""

    x: jax.Array | np.ndarray  # (K, 6): position (m), velocity (m/s)
    u: jax.Array | np.ndarray  # (K, 3): force (N)
    t: jax.Array | np.ndarray  # (K,): time (s)

    @property
    def n_intervals(self) -> int:
        return int(np.shape(self.x)[0]) - 1

    def to_dataframe(self) -> pd.DataFrame:
        data = np.column_stack([np.asarray(self.t), np.asarray(self.x), np.asarray(self.u)])
        return pd.DataFrame(data, columns=list(COLUMNS))

    def to_csv(self, path: Path) -> None:
        self.to_dataframe().to_csv(path, index=False, float_format="%.12g")

    @classmethod
    def from_dataframe(cls, frame: pd.DataFrame) -> Trajectory:
        missing = [c for c in COLUMNS if c not in frame.columns]
        if missing:
            raise ValueError(f"trajectory table lacks columns {missing}")
        return cls(
            x=frame[list(STATE_COLUMNS)].to_numpy(float),
            u=frame[list(CONTROL_COLUMNS)].to_numpy(float),
            t=frame["t"].to_numpy(float),
        )

    @classmethod
    def from_csv(cls, path: Path) -> Trajectory:
        return cls.from_dataframe(pd.read_csv(path))
