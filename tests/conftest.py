"""Test configuration: float64 everywhere and loud rank promotion, as in diffrax's suite."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
