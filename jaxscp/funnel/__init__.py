"""Funnel synthesis in discrete time with an independently checked certificate."""

from jaxscp.funnel.certificate import Certificate, certify, point_ellipsoid_distance
from jaxscp.funnel.synthesis import Funnel, FunnelConfig, FunnelProblem, synthesize

__all__ = [
    "Certificate",
    "Funnel",
    "FunnelConfig",
    "FunnelProblem",
    "certify",
    "point_ellipsoid_distance",
    "synthesize",
]
