"""GHM methods, one module each, behind the ``METHODS`` registry."""

from tdflow.methods import gan, mc_cfm, td2_cfm, td2_dd, td_cfm, td_dd, vae  # noqa: F401  (registers)
from tdflow.methods.base import METHODS, Batch, Context, Method, get_method

__all__ = ["METHODS", "Batch", "Context", "Method", "get_method"]
