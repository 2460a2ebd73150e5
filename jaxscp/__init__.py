"""jaxscp: robust SCP trajectory planning for a quadrotor under wind, and its Monte Carlo
evaluation in JAX."""

__version__ = "0.1.0"
