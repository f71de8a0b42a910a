"""wam_jax: the InternW0-Delta World Action Model in JAX / Flax NNX."""

from wam_jax import configs, inference, losses
from wam_jax.batch import example_batch
from wam_jax.model import WorldActionModel
from wam_jax.params import count_params

__all__ = ["configs", "inference", "losses", "example_batch", "WorldActionModel",
           "count_params"]
