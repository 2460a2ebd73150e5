"""The thesis's robustness strategies, each one small object behind `closed_loop.Strategy`."""

from jaxscp.strategies.feedback import Lqr, OpenLoop
from jaxscp.strategies.replanning import RecedingScp, TrackingScp

__all__ = ["Lqr", "OpenLoop", "RecedingScp", "TrackingScp"]
