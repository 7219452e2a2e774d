"""wam4d: offline 4D teacher-feature caching, training and evaluation for 4D-WAM."""

import os as _os
import sys as _sys

__version__ = "0.1.0"

# OpenMP threads that wait at a barrier spin on their core by default. Beside any other busy
# process a spinning thread takes the core its partner needs, and two 2-thread torch jobs on
# 2 cores then run 10-20x slower each (results/bench_shared). Passive waiting makes an idle
# thread sleep: shared it keeps the slowdown near the cores' fair share; alone it costs a
# model with many short parallel regions some speed (the v3 recipe's 58-token step: about
# 18 %, results/metaworld_cpu_v3/recipe/README.md), a price worth a tenfold saving. The
# OpenMP runtime reads this once, when torch loads, so it is set here, before any wam4d
# module imports torch; an explicit OMP_WAIT_POLICY is kept. The policy
# changes when threads sleep, never what they compute.
#: True when torch was loaded before wam4d with no wait policy: the setting below came too late.
LATE_WAIT_POLICY = "torch" in _sys.modules and "OMP_WAIT_POLICY" not in _os.environ
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
