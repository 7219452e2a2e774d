"""``wam4d eval ANALYSIS``: :func:`evaluate`, the API that runs one analysis of ``ANALYSES`` by name."""

from __future__ import annotations

import argparse
from typing import Any

from wam4d.analysis import ANALYSES, TOKEN_ANALYSES
from wam4d.config import EvalConfig
from wam4d.errors import Wam4dError
from wam4d.eval.analyses import perturbation_listing
from wam4d.eval.runner import prepare


def evaluate(cfg: EvalConfig, analysis: str = "rollouts", *, resume: bool = False,
             overwrite: bool = False, feature: str = "") -> Any:
    """Run one analysis of ``ANALYSES`` on the checkpoint ``cfg`` names.

    ``feature`` is the cache feature the token analyses (probe, similarity) read;
    empty means the one the checkpoint was trained on.
    """
    ANALYSES.check(analysis)
    if analysis in TOKEN_ANALYSES and cfg.policy != "checkpoint":
        raise Wam4dError(f"eval {analysis} reads the block tokens of a wam4d checkpoint; "
                         f"eval.policy={cfg.policy} has none (use eval.policy=checkpoint)")
    ctx = prepare(cfg)
    ctx.feature = feature
    return ANALYSES.get(analysis)(ctx, resume=resume, overwrite=overwrite)


def cli_eval(section: EvalConfig, args: argparse.Namespace) -> int:
    """Handler of ``wam4d eval [ANALYSIS]``."""
    if getattr(args, "list_perturbations", False):
        print(perturbation_listing())
        return 0
    evaluate(section, getattr(args, "analysis", None) or "rollouts",
             resume=bool(getattr(args, "resume", False)), overwrite=bool(getattr(args, "overwrite", False)))
    return 0
