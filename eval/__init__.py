"""The eval stage: closed-loop rollouts under perturbations, video prediction, probes, similarity.

Perturbations and analyses are registered here by name and imported on first use."""

from wam4d.registry import Registry

PERTURBATIONS = Registry("perturbation", {
    "camera": "wam4d.eval.perturb_visual:CameraPose",
    "robot": "wam4d.eval.perturb:RobotInit",
    "language": "wam4d.eval.perturb_language:Language",
    "light": "wam4d.eval.perturb_visual:Lighting",
    "background": "wam4d.eval.perturb_visual:Background",
    "noise": "wam4d.eval.perturb:SensorNoise",
    "layout": "wam4d.eval.perturb:Layout",
    # LIBERO: LIBERO-Plus's own variants, light and background approximated (perturb_libero.py)
    "libero/camera": "wam4d.eval.perturb_libero:NativeCamera",
    "libero/robot": "wam4d.eval.perturb_libero:NativeRobot",
    "libero/language": "wam4d.eval.perturb_libero:NativeLanguage",
    "libero/light": "wam4d.eval.perturb_libero:LiberoLighting",
    "libero/background": "wam4d.eval.perturb_libero:LiberoBackground",
    "libero/noise": "wam4d.eval.perturb_libero:NativeNoise",
    "libero/layout": "wam4d.eval.perturb_libero:NativeLayout",
})

# Every analysis ``wam4d eval`` runs, by name: (ctx, *, resume, overwrite) -> result.
ANALYSES = Registry("analysis", {
    "rollouts": "wam4d.eval.analyses:rollouts",
    "suite": "wam4d.eval.analyses:suite",
    "clean2rand": "wam4d.eval.analyses:clean2rand",
    "viz-perturbations": "wam4d.eval.analyses:viz_pictures",
    "videopred": "wam4d.eval.videopred:run_videopred",
    "probe": "wam4d.eval.probes:run_probe",
    "similarity": "wam4d.eval.similarity:run_similarity",
})

# One line per analysis for ``wam4d eval --help`` (what it runs).
ANALYSIS_SUMMARIES = {
    "rollouts": "clean plus one condition per eval.perturbations",
    "suite": "clean plus every eval.suite dimension at eval.level (the LIBERO-Plus table)",
    "clean2rand": "clean, and every eval.randomize perturbation at once",
    "viz-perturbations": "a picture grid per perturbation (no policy)",
    "videopred": "PSNR / SSIM of predicted against simulated (or held-out demo) frames",
    "probe": "trajectory probes on frozen WAM tokens (needs the cache)",
    "similarity": "every block's token similarity to the teacher's (needs the cache)",
}
