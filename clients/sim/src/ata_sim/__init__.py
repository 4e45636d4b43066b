"""ata-sim: a MuJoCo tabletop benchmark for ata (scene specs, suites, env, scripted expert, demos).

from ata_sim.spec import SceneSpec, load_suite, SUITES_DIR
from ata_sim.env import TabletopEnv, Observation, CameraParams
from ata_sim.expert import ScriptedExpert
"""

import os

# Offscreen rendering on the CPU; must be chosen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
