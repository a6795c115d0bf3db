"""Keep JAX strict in every test: no silent rank promotion, float32 by default."""

import jax

jax.config.update("jax_numpy_rank_promotion", "raise")
jax.config.update("jax_enable_x64", False)
