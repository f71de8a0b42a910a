"""Fixed-seed stand-ins for the frozen encoders, with the real encoders' interfaces.

They let the demo and the tests run the whole data path (cache, batches, training) on a CPU
without downloaded weights: a mean-pool + projection in place of the Wan2.2 VAE's one-frame
encode, hashed word embeddings in place of UMT5, and latent tokens + words in place of the
VLM. Each returns (encode function, fingerprint); the fingerprint keys the feature cache.
"""

from __future__ import annotations

import hashlib

import numpy as np


def projection_encoder(channels: int = 48, stride: int = 16, seed: int = 0):
  """uint8 [N, H, W, 3] -> float32 [N, H/stride, W/stride, channels] (VAE stand-in)."""
  w = np.random.default_rng(seed).standard_normal((3, channels)).astype(np.float32)

  def encode(x: np.ndarray) -> np.ndarray:
    n, h, wd, _ = x.shape
    pooled = x.reshape(n, h // stride, stride, wd // stride, stride, 3).mean((2, 4)) / 127.5 - 1
    return (pooled.astype(np.float32) @ w).astype(np.float32)

  return encode, f"projection-c{channels}-s{stride}-seed{seed}"


def _word_ids(text: str, vocab: int) -> list[int]:
  return [int.from_bytes(hashlib.sha1(w.encode()).digest()[:4], "little") % vocab
          for w in text.lower().split()]


def text_encoder(length: int, dim: int, vocab: int = 4096, seed: int = 1):
  """str -> float32 [length, dim]: one embedding per word, zero past the prompt (UMT5 stand-in)."""
  table = np.random.default_rng(seed).standard_normal((vocab, dim)).astype(np.float32)

  def encode(texts: list[str]) -> np.ndarray:
    out = np.zeros((len(texts), length, dim), np.float32)
    for i, t in enumerate(texts):
      ids = _word_ids(t, vocab)[:length]
      out[i, :len(ids)] = table[ids]
    return out

  return encode, f"hash-words-v{vocab}-l{length}-d{dim}-seed{seed}"


def vlm_encoder(length: int, dim: int, latent_channels: int, vocab: int = 4096, seed: int = 2):
  """(current latent [h, w, C], instruction) -> (float32 [length, dim + 1]): tokens, then a
  validity column; valid tokens first (latent patches, then words), as the model expects."""
  rng = np.random.default_rng(seed)
  proj = rng.standard_normal((latent_channels, dim)).astype(np.float32) / np.sqrt(latent_channels)
  table = rng.standard_normal((vocab, dim)).astype(np.float32)

  def encode(items: list[tuple[np.ndarray, str]]) -> np.ndarray:
    out = np.zeros((len(items), length, dim + 1), np.float32)
    for i, (z, text) in enumerate(items):
      tokens = np.concatenate([z.reshape(-1, z.shape[-1]) @ proj, table[_word_ids(text, vocab)]])
      n = min(len(tokens), length)
      out[i, :n, :dim], out[i, :n, dim] = tokens[:n], 1.0
    return out

  return encode, f"latent-words-l{length}-d{dim}-c{latent_channels}-seed{seed}"


def descriptor_teacher(dim: int = 1430, components: int = 5, seed: int = 3):
  """Window latents [3 + F, h, w, C] -> float32 [dim] (the Track4World descriptor stand-in).

  Like the real teacher's clip descriptor it summarises motion over the action horizon:
  per future slice the spatial mean and spread of its change from the current latent, then a
  fixed projection split into `components` parts, each l2-normalised (as the paper does).
  """
  sizes = [dim // components + (i < dim % components) for i in range(components)]
  proj = {}

  def encode(windows: list[np.ndarray]) -> np.ndarray:
    out = np.zeros((len(windows), dim), np.float32)
    for i, z in enumerate(windows):
      diff = z[3:] - z[2:3]                               # future slices minus current
      feat = np.concatenate([diff.mean((1, 2)), diff.std((1, 2))], -1).reshape(-1)
      w = proj.get(feat.size)
      if w is None:
        w = proj[feat.size] = np.random.default_rng(seed).standard_normal(
            (feat.size, dim)).astype(np.float32) / np.sqrt(feat.size)
      parts = np.split(feat @ w, np.cumsum(sizes)[:-1])
      out[i] = np.concatenate([p / max(np.linalg.norm(p), 1e-8) for p in parts])
    return out

  return encode, f"motion-stats-d{dim}-k{components}-seed{seed}"
