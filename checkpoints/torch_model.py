"""PyTorch reference of the whole WorldActionModel, for deployment and sharing.

Standalone on purpose: it needs torch and numpy only (no JAX), reads the exported
`config.json`, and loads the exported `model.safetensors` strictly. It mirrors
`wam_jax.model` module for module (same names, PyTorch weight layouts), including the
directed MoT mask (dense here), valid-first contexts, per-segment modulation, Causal Imprint,
the 4D student and cached inference (`prefill` + `action_velocity` + `sample_actions`).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

# The directed mask of DESIGN §4 (the same table as wam_jax.attention.ALLOWED).
_OBS = ("A", "R", "C")
ALLOWED = {"A": _OBS, "R": _OBS, "C": _OBS, "Delta": _OBS + ("Delta",),
           "F": _OBS + ("Delta", "F"), "Act": _OBS + ("Delta", "Act")}


def group_mask(q_layout, k_layout) -> torch.Tensor:
  rows = [g for g, n in q_layout for _ in range(n)]
  cols = [g for g, n in k_layout for _ in range(n)]
  return torch.tensor([[c in ALLOWED[r] for c in cols] for r in rows])


class Derived:
  """The config's derived sizes (as `wam_jax.configs.ModelConfig` properties)."""

  def __init__(self, c: dict):
    self.__dict__.update(c)
    self.attn_dim = c["num_heads"] * c["head_dim"]
    self.lh, self.lw = c["canvas_height"] // c["vae_stride"], c["canvas_width"] // c["vae_stride"]
    self.grid = (self.lh // c["patch"], self.lw // c["patch"])
    self.P = self.grid[0] * self.grid[1]
    self.patch_dim = c["patch"] ** 2 * c["latent_channels"]
    up = lambda n: -(-n // c["context_multiple"]) * c["context_multiple"]
    self.video_ctx_len, self.action_ctx_len = up(c["t5_len"] + 1), up(c["vlm_len"] + 1)


def rope_tables(positions: np.ndarray, head_dim: int, theta: float):
  hw = 2 * (head_dim // 6)
  angles = []
  for axis, dim in enumerate((head_dim - 2 * hw, hw, hw)):
    inv = 1.0 / theta ** (np.arange(0, dim, 2, dtype=np.float64) / dim)
    angles.append(np.outer(positions[:, axis], inv))
  a = np.concatenate(angles, -1)
  return torch.from_numpy(np.cos(a).astype(np.float32)), torch.from_numpy(np.sin(a).astype(np.float32))


def frame_positions(d: Derived, frames):
  gh, gw = d.grid
  h, w = np.meshgrid(np.arange(gh), np.arange(gw), indexing="ij")
  return np.concatenate([np.stack([np.full(gh * gw, f, np.float64), h.ravel(), w.ravel()], -1)
                         for f in frames], 0)


def action_positions(d: Derived):
  gh, gw = d.grid
  f = 2.0 + (np.arange(d.action_horizon, dtype=np.float64) + 1.0) / d.future_stride
  return np.stack([f, np.full_like(f, (gh - 1) / 2), np.full_like(f, (gw - 1) / 2)], -1)


def apply_rope(x_BLHK, cos, sin):
  x = x_BLHK.float().unflatten(-1, (-1, 2))
  x0, x1 = x[..., 0], x[..., 1]
  c, s = cos[None, :, None], sin[None, :, None]
  return torch.stack([x0 * c - x1 * s, x0 * s + x1 * c], -1).flatten(-2).type_as(x_BLHK)


class RMSNorm(nn.Module):
  def __init__(self, dim, eps):
    super().__init__()
    self.weight, self.eps = nn.Parameter(torch.ones(dim)), eps

  def forward(self, x):
    x32 = x.float()
    return (x32 * torch.rsqrt(x32.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight).type_as(x)


class MLP(nn.Module):
  def __init__(self, din, dh, dout, act):
    super().__init__()
    self.fc1, self.fc2, self.act = nn.Linear(din, dh), nn.Linear(dh, dout), act

  def forward(self, x):
    return self.fc2(self.act(self.fc1(x)))


def gelu_tanh(x):
  return F.gelu(x, approximate="tanh")


def sinusoidal(t, dim):
  half = dim // 2
  freqs = torch.pow(10000.0, -torch.arange(half, dtype=torch.float32) / half)
  a = t.float()[..., None] * freqs
  return torch.cat([torch.cos(a), torch.sin(a)], -1)


class TimeEmbedding(nn.Module):
  def __init__(self, freq_dim, dim):
    super().__init__()
    self.embed, self.project = MLP(freq_dim, dim, dim, F.silu), nn.Linear(dim, 6 * dim)
    self.freq_dim, self.dim = freq_dim, dim

  def forward(self, sigma):
    e = self.embed(sinusoidal(1000.0 * sigma, self.freq_dim))
    return e, self.project(F.silu(e)).unflatten(-1, (6, self.dim))


def adaln(x, shift, scale, eps):
  b, l, d = x.shape
  s = shift.shape[1]
  x = F.layer_norm(x.float(), (d,), eps=eps).view(b, s, l // s, d)
  return (x * (1 + scale[:, :, None]) + shift[:, :, None]).view(b, l, d)


def gate(y, g):
  b, l, d = y.shape
  return (y.float().view(b, g.shape[1], l // g.shape[1], d) * g[:, :, None]).view(b, l, d)


class Attention(nn.Module):
  def __init__(self, dim, inner, head_dim, eps):
    super().__init__()
    self.q, self.k, self.v = nn.Linear(dim, inner), nn.Linear(dim, inner), nn.Linear(dim, inner)
    self.o = nn.Linear(inner, dim)
    self.norm_q, self.norm_k, self.head_dim = RMSNorm(inner, eps), RMSNorm(inner, eps), head_dim

  def heads(self, x):
    return x.unflatten(-1, (-1, self.head_dim))

  def query(self, x):
    return self.heads(self.norm_q(self.q(x)))

  def key_value(self, x):
    return self.heads(self.norm_k(self.k(x))), self.heads(self.v(x))


def sdpa(q, k, v, mask):
  """q [B, L, H, K], k/v [B, S, H, K], boolean mask broadcastable to [B, H, L, S]."""
  o = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2),
                                     attn_mask=mask)
  return o.transpose(1, 2)


class DiTBlock(nn.Module):
  def __init__(self, dim, ffn, attn_dim, head_dim, eps):
    super().__init__()
    self.modulation = nn.Parameter(torch.randn(6, dim) / math.sqrt(dim))
    self.self_attn = Attention(dim, attn_dim, head_dim, eps)
    self.norm3 = nn.LayerNorm(dim, eps=eps)
    self.cross_attn = Attention(dim, dim, head_dim, eps)
    self.ffn = MLP(dim, ffn, dim, gelu_tanh)
    self.eps = eps

  def mod(self, e0):
    t = self.modulation[None, None] + e0.float()
    return [t[:, :, i] for i in range(6)]

  def qkv(self, x, mod, cos, sin):
    h = adaln(x, mod[0], mod[1], self.eps)
    k, v = self.self_attn.key_value(h)
    return apply_rope(self.self_attn.query(h), cos, sin), apply_rope(k, cos, sin), v

  def finish(self, x, o, mod, ck, cv, ctx_len):
    x = x + gate(self.self_attn.o(o.flatten(-2)), mod[2])
    mask = (torch.arange(ck.shape[1])[None] < ctx_len[:, None])[:, None, None, :]
    c = sdpa(self.cross_attn.query(self.norm3(x)), ck, cv, mask)
    x = x + self.cross_attn.o(c.flatten(-2)).float()
    return x + gate(self.ffn(adaln(x, mod[3], mod[4], self.eps)), mod[5])


class MoTBlock(nn.Module):
  def __init__(self, d: Derived):
    super().__init__()
    self.video = DiTBlock(d.video_dim, d.video_ffn_dim, d.attn_dim, d.head_dim, d.eps)
    self.action = DiTBlock(d.action_dim, d.action_ffn_dim, d.attn_dim, d.head_dim, d.eps)


class ModulatedHead(nn.Module):
  def __init__(self, dim, out, eps):
    super().__init__()
    self.modulation = nn.Parameter(torch.randn(2, dim) / math.sqrt(dim))
    self.head, self.eps = nn.Linear(dim, out), eps

  def forward(self, x, e):
    t = self.modulation[None, None] + e[:, :, None]
    return self.head(adaln(x, t[:, :, 0], t[:, :, 1], self.eps))


class MultiHeadAttention(nn.Module):
  def __init__(self, dim, heads):
    super().__init__()
    self.q, self.k, self.v, self.o = (nn.Linear(dim, dim) for _ in range(4))
    self.heads = heads

  def forward(self, x, mem):
    split = lambda t: t.unflatten(-1, (self.heads, -1))
    return self.o(sdpa(split(self.q(x)), split(self.k(mem)), split(self.v(mem)), None).flatten(-2))


class DecoderLayer(nn.Module):
  def __init__(self, dim, heads, ffn, eps):
    super().__init__()
    self.norm1, self.norm2, self.norm3 = (nn.LayerNorm(dim, eps=eps) for _ in range(3))
    self.self_attn, self.cross_attn = MultiHeadAttention(dim, heads), MultiHeadAttention(dim, heads)
    self.ffn = MLP(dim, ffn, dim, gelu_tanh)

  def forward(self, q, mem):
    h = self.norm1(q)
    q = q + self.self_attn(h, h)
    q = q + self.cross_attn(self.norm2(q), mem)
    return q + self.ffn(self.norm3(q))


class FourDStudent(nn.Module):
  def __init__(self, d: Derived):
    super().__init__()
    self.proj = nn.Linear(d.video_dim, d.student_dim)
    self.queries = nn.Parameter(torch.zeros(d.student_queries, d.student_dim))
    self.layers = nn.ModuleList([DecoderLayer(d.student_dim, d.student_heads, d.student_ffn_dim, d.eps)
                                 for _ in range(d.student_layers)])
    self.norm = nn.LayerNorm(d.student_dim, eps=d.eps)
    self.out = nn.Linear(d.student_dim, d.descriptor_dim)

  def forward(self, tokens):
    mem = self.proj(tokens)
    q = self.queries.expand(tokens.shape[0], -1, -1)
    for layer in self.layers:
      q = layer(q, mem)
    return self.out(self.norm(q).mean(1))


def patchify(z, p):
  b, t, h, w, c = z.shape
  return z.view(b, t, h // p, p, w // p, p, c).permute(0, 1, 2, 4, 3, 5, 6).reshape(b, t * (h // p) * (w // p), -1)


def unpatchify(x, t, h, w, p):
  b = x.shape[0]
  return x.view(b, t, h // p, w // p, p, p, -1).permute(0, 1, 2, 4, 3, 5, 6).reshape(b, t, h, w, -1)


class WorldActionModel(nn.Module):
  def __init__(self, config: dict):
    super().__init__()
    d = self.d = Derived(config)
    dv, da = d.video_dim, d.action_dim
    self.patch_embedding = nn.Linear(d.patch_dim, dv)
    self.text_embedding = MLP(d.text_dim, dv, dv, gelu_tanh)
    self.time_embedding = TimeEmbedding(d.freq_dim, dv)
    self.head = ModulatedHead(dv, d.patch_dim, d.eps)
    self.blocks = nn.ModuleList([MoTBlock(d) for _ in range(d.num_layers)])
    self.video_state = nn.Linear(d.canonical_dim, dv)
    self.imprint_tokens = nn.Parameter(torch.zeros(d.P, dv))
    self.delta_head = ModulatedHead(dv, d.num_future * d.patch_dim, d.eps)
    self.action_in = nn.Linear(2 * d.canonical_dim, da)
    self.action_state = nn.Linear(d.canonical_dim, da)
    self.action_time = TimeEmbedding(d.freq_dim, da)
    self.vlm_embedding = MLP(d.vlm_dim, da, da, gelu_tanh)
    self.action_head = ModulatedHead(da, d.canonical_dim, d.eps)
    self.student = FourDStudent(d)

  # ---- inputs ----
  def embed_frames(self, z):
    return self.patch_embedding(patchify(z, self.d.patch)).float()

  def video_context(self, obs):
    ctx = torch.cat([self.text_embedding(obs["t5_embedding"]).float(),
                     self.video_state(obs["state"])[:, None].float()], 1)
    ctx = F.pad(ctx, (0, 0, 0, self.d.video_ctx_len - ctx.shape[1]))
    return ctx, torch.full((ctx.shape[0],), self.d.t5_len + 1)

  def action_context(self, obs):
    vlm, mask = obs["vlm_context"], obs["vlm_mask"].bool()
    if vlm.shape[1] > self.d.vlm_len:
      raise ValueError(f"VLM context has {vlm.shape[1]} tokens, more than vlm_len={self.d.vlm_len}")
    order = torch.sort((~mask).int(), dim=1, stable=True).indices
    vlm = torch.gather(vlm, 1, order[..., None].expand_as(vlm))
    n = mask.sum(1)
    keep = torch.arange(vlm.shape[1])[None] < n[:, None]
    ctx = self.vlm_embedding(vlm).float() * keep[..., None]
    ctx = torch.cat([self.action_state(obs["state"])[:, None].float(), ctx], 1)
    return F.pad(ctx, (0, 0, 0, self.d.action_ctx_len - ctx.shape[1])), 1 + n

  def action_tokens(self, a, m):
    m = m.float()
    return self.action_in(torch.cat([a * m, m], -1)).float()

  # ---- passes ----
  def forward(self, obs, future, future_sigma, actions, action_sigma):
    """Training forward: video/action velocity, Delta, align taps, student descriptor."""
    d, b = self.d, future.shape[0]
    p = d.P
    x_v = torch.cat([self.embed_frames(obs["observed_latents"]),
                     self.imprint_tokens.expand(b, -1, -1).float(), self.embed_frames(future)], 1)
    sig_v = torch.cat([torch.zeros(b, 4), future_sigma.float()], 1)
    e_v, e0_v = self.time_embedding(sig_v)
    e_a, e0_a = self.action_time(action_sigma)
    cos_v, sin_v = rope_tables(frame_positions(d, [0, 1, 2, 2] + list(range(3, 3 + d.num_future))),
                               d.head_dim, d.rope_theta)
    cos_a, sin_a = rope_tables(action_positions(d), d.head_dim, d.rope_theta)
    ctx_v, len_v = self.video_context(obs)
    ctx_a, len_a = self.action_context(obs)
    x_a = self.action_tokens(actions, obs["action_mask"])
    layout = (("A", p), ("R", p), ("C", p), ("Delta", p), ("F", d.num_future * p),
              ("Act", d.action_horizon))
    mask = group_mask(layout, layout)
    taps = {}
    lv = x_v.shape[1]
    for i, blk in enumerate(self.blocks):
      mv, ma = blk.video.mod(e0_v), blk.action.mod(e0_a)
      qv, kv, vv = blk.video.qkv(x_v, mv, cos_v, sin_v)
      qa, ka, va = blk.action.qkv(x_a, ma, cos_a, sin_a)
      o = sdpa(torch.cat([qv, qa], 1), torch.cat([kv, ka], 1), torch.cat([vv, va], 1), mask)
      x_v = blk.video.finish(x_v, o[:, :lv], mv, *blk.video.cross_attn.key_value(ctx_v), len_v)
      x_a = blk.action.finish(x_a, o[:, lv:], ma, *blk.action.cross_attn.key_value(ctx_a), len_a)
      if i + 1 == d.align_source_block:
        taps["align_source"] = x_v[:, 3 * p:4 * p]
      if i + 1 == d.align_target_block:
        taps["align_target"] = x_v[:, lv - p:]
      if i + 1 == d.student_block:
        taps["student"] = x_v[:, :3 * p]
    delta = self.delta_head(x_v[:, 3 * p:4 * p], e_v[:, 3:4])
    delta = delta.view(b, p, d.num_future, -1).transpose(1, 2).reshape(b, -1, d.patch_dim)
    up = lambda x: unpatchify(x, d.num_future, d.lh, d.lw, d.patch)
    return {"video_velocity": up(self.head(x_v[:, 4 * p:], e_v[:, 4:])),
            "action_velocity": self.action_head(x_a, e_a), "delta": up(delta),
            "descriptor": self.student(taps.pop("student")), **taps}

  def prefill(self, obs):
    d = self.d
    b, p = obs["observed_latents"].shape[0], d.P
    x_v = torch.cat([self.embed_frames(obs["observed_latents"]),
                     self.imprint_tokens.expand(b, -1, -1).float()], 1)
    _, e0 = self.time_embedding(torch.zeros(b, 4))
    cos, sin = rope_tables(frame_positions(d, [0, 1, 2, 2]), d.head_dim, d.rope_theta)
    ctx_v, len_v = self.video_context(obs)
    ctx_a, len_a = self.action_context(obs)
    layout = (("A", p), ("R", p), ("C", p), ("Delta", p))
    mask = group_mask(layout, layout)
    cache = {"k": [], "v": [], "ctx_k": [], "ctx_v": [], "ctx_len": len_a,
             "action_mask": obs["action_mask"].bool()}
    for blk in self.blocks:
      m = blk.video.mod(e0)
      q, k, v = blk.video.qkv(x_v, m, cos, sin)
      x_v = blk.video.finish(x_v, sdpa(q, k, v, mask), m, *blk.video.cross_attn.key_value(ctx_v), len_v)
      ck, cv = blk.action.cross_attn.key_value(ctx_a)
      for name, t in (("k", k), ("v", v), ("ctx_k", ck), ("ctx_v", cv)):
        cache[name].append(t)
    return cache

  def action_velocity(self, cache, actions, sigma):
    d = self.d
    e, e0 = self.action_time(sigma)
    cos, sin = rope_tables(action_positions(d), d.head_dim, d.rope_theta)
    x = self.action_tokens(actions, cache["action_mask"])
    for i, blk in enumerate(self.blocks):
      m = blk.action.mod(e0)
      q, k, v = blk.action.qkv(x, m, cos, sin)
      o = sdpa(q, torch.cat([cache["k"][i], k], 1), torch.cat([cache["v"][i], v], 1), None)
      x = blk.action.finish(x, o, m, cache["ctx_k"][i], cache["ctx_v"][i], cache["ctx_len"])
    return self.action_head(x, e)

  @torch.no_grad()
  def sample_actions(self, cache, noise, num_steps=10, prefix=None, prefix_len=0):
    """Euler from sigma = 1 to 0 starting at `noise`; RTC prefix held at sigma = 0."""
    mask = cache["action_mask"]
    hold = (torch.arange(mask.shape[1])[None] < torch.as_tensor(prefix_len).reshape(-1, 1))[..., None]
    prefix = torch.zeros_like(noise) if prefix is None else prefix
    sig = torch.linspace(1.0, 0.0, num_steps + 1)
    x = torch.where(hold, prefix, noise)
    for i in range(num_steps):
      s = torch.where(hold[..., 0], 0.0, sig[i]).expand(mask.shape[:2])
      x = torch.where(hold, prefix, x + (sig[i + 1] - sig[i]) * self.action_velocity(cache, x, s))
    return x * mask
