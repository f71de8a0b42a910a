"""Weight conversion CLI: a downloaded Wan2.2 folder in, PyTorch exports out.

    python -m experiments.convert import-wan --wan-dir PATH/Wan2.2-TI2V-5B-Diffusers --out runs/init
    python -m experiments.convert export --checkpoint runs/init --out runs/export

`import-wan` builds a fresh model of `--preset` (the action expert, Causal Imprint, student
and proprio encoders randomly initialised), loads the Wan2.2-TI2V-5B DiT into its video
expert (diffusers folder: `transformer/`; official folder: shards at the top level), checks
the checkpoint's config.json against the preset, and writes a parameters checkpoint.
`export` writes `model.safetensors` + `config.json` (+ `normalization.json`) for the
PyTorch reference, and `video_expert.safetensors` for diffusers' WanTransformer3DModel.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Annotated, Union

import tyro
from flax import nnx

from checkpoints import export as export_lib
from checkpoints import params_io
from wam_jax import configs, wan_weights
from wam_jax.model import WorldActionModel

# (diffusers key, official key, ModelConfig field)
_CONFIG_FIELDS = (("num_layers", "num_layers", "num_layers"), ("ffn_dim", "ffn_dim", "video_ffn_dim"),
                  ("in_channels", "in_dim", "latent_channels"), ("text_dim", "text_dim", "text_dim"),
                  ("freq_dim", "freq_dim", "freq_dim"))


def _check_config(path: str, cfg: configs.ModelConfig) -> None:
  file = os.path.join(path, "config.json")
  if not os.path.exists(file):
    return
  with open(file) as f:
    src = json.load(f)
  dim = src.get("dim") or src.get("num_attention_heads", 0) * src.get("attention_head_dim", 0)
  wrong = [f"dim {dim} != {cfg.video_dim}"] if dim and dim != cfg.video_dim else []
  for dk, ok, field in _CONFIG_FIELDS:
    value = src.get(dk, src.get(ok))
    if value is not None and value != getattr(cfg, field):
      wrong.append(f"{dk} {value} != {field} {getattr(cfg, field)}")
  if wrong:
    raise ValueError(f"{file} does not match preset {cfg.name!r}: " + "; ".join(wrong))


@dataclasses.dataclass(frozen=True)
class ImportWan:
  """Wan2.2 DiT folder -> parameters checkpoint of a fresh model."""

  wan_dir: str
  out: str
  preset: str = "wam-5b"
  seed: int = 0

  def run(self) -> str:
    cfg = configs.get(self.preset)
    sub = os.path.join(self.wan_dir, "transformer")
    path = sub if os.path.isdir(sub) else self.wan_dir
    _check_config(path, cfg)
    source = wan_weights.SafetensorsDir(path)
    model = nnx.jit(lambda: WorldActionModel(cfg, rngs=nnx.Rngs(self.seed)))()
    wan_weights.load_video_expert(model, source)
    out = params_io.save_params(model, self.out)
    print(f"imported {len(source.keys())} tensors ({wan_weights.detect_naming(source.keys())} "
          f"naming) from {path} into {cfg.name}; parameters saved to {out}")
    return out


@dataclasses.dataclass(frozen=True)
class Export:
  """Parameters checkpoint -> PyTorch export directory."""

  checkpoint: str
  out: str
  preset: str = "wam-5b"
  normalization: str | None = None  # a JSON file of per-embodiment statistics

  def run(self) -> str:
    model = params_io.restore_model(configs.get(self.preset), self.checkpoint)
    stats = None
    if self.normalization:
      with open(self.normalization) as f:
        stats = json.load(f)
    out = export_lib.export(model, self.out, stats)
    print(f"exported {self.checkpoint} to {out}")
    return out


Command = Union[Annotated[ImportWan, tyro.conf.subcommand("import-wan")],
                Annotated[Export, tyro.conf.subcommand("export")]]

if __name__ == "__main__":
  tyro.cli(Command).run()
