"""Command-line options that several commands share (``run`` and ``live``)."""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from optincam.config import RunConfig

__all__ = ["add_masking_options", "with_masking_options"]


def add_masking_options(p: argparse.ArgumentParser) -> None:
    """``--masking``, ``--style``, ``--background``, ``--opt-out``."""
    p.add_argument("--masking", choices=("auto", "silhouette", "box"), default=None,
                   help="reveal each shown person's silhouette (inside their box) or their "
                        "whole box (default auto: silhouette where the model and "
                        "ai-edge-litert are installed)")
    p.add_argument("--style", choices=("background", "blur", "pixelate", "fill"),
                   default=None, help="what hidden pixels show (default background)")
    p.add_argument("--background", metavar="IMAGE", default=None,
                   help="a clean image of the scene without people, for the hidden pixels "
                        "(default: built from pixels no detected person covers)")
    p.add_argument("--opt-out", action="store_true",
                   help="mask the tagged people and show everyone else")


def with_masking_options(config: RunConfig, args: argparse.Namespace) -> RunConfig:
    """``config`` with what :func:`add_masking_options`' options say."""
    masking = {k: v for k, v in (("mode", args.masking), ("style", args.style),
                                  ("background_image", args.background)) if v is not None}
    if args.opt_out:
        masking["opt_out"] = True
    return replace(config, masking=replace(config.masking, **masking)) if masking else config
