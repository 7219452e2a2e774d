"""The eval stage: closed-loop rollouts of a policy, clean and under perturbations, and suites.

Perturbations are registered here by name and imported on first use; the analyses
``wam4d eval`` runs are named in :data:`wam4d.analysis.ANALYSES`."""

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
