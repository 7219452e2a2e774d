"""What trained models hold, read on the eval stage's runs: probes, block similarity, video prediction.

``ANALYSES`` names everything ``wam4d eval`` runs: the eval stage's rollouts
and suites (:mod:`wam4d.eval.analyses`) and the analyses of this package, each
imported on first use; :func:`wam4d.analysis.run.evaluate` runs one by name."""

from wam4d.registry import Registry

# Every analysis ``wam4d eval`` runs, by name: (ctx, *, resume, overwrite) -> result.
ANALYSES = Registry("analysis", {
    "rollouts": "wam4d.eval.analyses:rollouts",
    "suite": "wam4d.eval.analyses:suite",
    "clean2rand": "wam4d.eval.analyses:clean2rand",
    "viz-perturbations": "wam4d.eval.analyses:viz_pictures",
    "libero-plus": "wam4d.eval.libero_plus_run:run_libero_plus",
    "videopred": "wam4d.analysis.videopred:run_videopred",
    "probe": "wam4d.analysis.probes:run_probe",
    "similarity": "wam4d.analysis.similarity:run_similarity",
})

# One line per analysis for ``wam4d eval --help`` (what it runs).
ANALYSIS_SUMMARIES = {
    "rollouts": "clean plus one condition per eval.perturbations",
    "suite": "clean plus every eval.suite dimension at eval.level (the LIBERO-Plus table)",
    "clean2rand": "clean, and every eval.randomize perturbation at once",
    "viz-perturbations": "a picture grid per perturbation (no policy)",
    "libero-plus": "LIBERO-Plus as its authors run it (every classified variant, or a share)",
    "videopred": "PSNR / SSIM of predicted against simulated (or held-out demo) frames",
    "probe": "trajectory probes on frozen WAM tokens (needs the cache)",
    "similarity": "every block's token similarity to the teacher's (needs the cache)",
}

# The analyses that read a checkpoint's block tokens.
TOKEN_ANALYSES = ("probe", "similarity")
