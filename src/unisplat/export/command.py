"""``unisplat export CKPT --out DIR``: the encoder of a pretraining or downstream checkpoint, alone.

A :class:`~unisplat.tasks.PretrainTask` checkpoint is rebuilt with ``load_unisplat``; a downstream checkpoint
(:mod:`unisplat.tasks.downstream`) carries its (possibly fine-tuned) encoder's constructor arguments under
``unisplat_encoder``. Either way the result is the folder :func:`unisplat.load_encoder` reads.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Sequence

from unisplat.export.encoder import CHECKPOINT_KEY, save_encoder
from unisplat.models.encoder import MultiViewEncoder


def read_checkpoint(path: str | os.PathLike, who: str) -> dict:
    """A Lightning checkpoint loaded without running code (:mod:`unisplat.safeload`); errors name the file."""
    from unisplat.safeload import UnsafeFileError, load_torch_file

    if not os.path.isfile(path):
        raise FileNotFoundError(f"{who}: no checkpoint file at {str(path)!r}")
    try:
        ckpt = load_torch_file(path, map_location="cpu")
    except (ValueError, UnsafeFileError) as err:
        raise ValueError(f"{who}: {str(path)!r} is not a loadable torch checkpoint ({err})") from None
    if not isinstance(ckpt, dict) or not isinstance(ckpt.get("state_dict"), dict):
        raise ValueError(f"{who}: {str(path)!r} is not a Lightning checkpoint (no 'state_dict')")
    return ckpt


def checkpoint_encoder(path: str | os.PathLike) -> tuple[MultiViewEncoder, str]:
    """The encoder held by a pretraining or downstream checkpoint, and which kind it was."""
    ckpt = read_checkpoint(path, "unisplat export")
    stored = ckpt.get(CHECKPOINT_KEY)
    if isinstance(stored, dict):
        prefix = stored["prefix"]
        encoder = MultiViewEncoder(**stored["config"])
        state = {k[len(prefix) :]: t for k, t in ckpt["state_dict"].items() if k.startswith(prefix)}
        encoder.load_state_dict(state, strict=True)
        return encoder, "downstream"
    if isinstance(ckpt.get("hyper_parameters"), dict) and "model_config" in ckpt["hyper_parameters"]:
        from unisplat.models.unisplat import load_unisplat

        return load_unisplat(str(path), map_location="cpu").encoder, "pretrain"
    raise ValueError(
        f"unisplat export: {str(path)!r} is neither a UniSplat pretraining checkpoint (hyper_parameters['model_config']) "
        f"nor a downstream one ({CHECKPOINT_KEY!r})"
    )


def export_encoder(checkpoint: str | os.PathLike, out_dir: str | os.PathLike) -> Path:
    """Write the checkpoint's encoder to ``out_dir`` (``encoder.safetensors`` + ``encoder.json``)."""
    encoder, kind = checkpoint_encoder(checkpoint)
    return save_encoder(encoder.eval(), out_dir, source={"checkpoint": str(checkpoint), "kind": kind})


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="unisplat export",
        description="Export the encoder of a UniSplat checkpoint for other code (load it with unisplat.load_encoder).",
    )
    parser.add_argument("checkpoint", help="a PretrainTask or downstream-task Lightning checkpoint (.ckpt)")
    parser.add_argument("--out", required=True, help="folder to write encoder.safetensors and encoder.json into")
    args = parser.parse_args(argv)
    out = export_encoder(args.checkpoint, args.out)
    print(f"encoder written to {out} (load with: unisplat.load_encoder({str(out)!r}))")


__all__ = ["checkpoint_encoder", "export_encoder", "main", "read_checkpoint"]
