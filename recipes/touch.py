"""The main job: the paper's stage-wise pipeline, stage 0 to stage 3, on one command (a Hydra app).

    python recipes/touch.py                                     # laptop-CPU budget, the whole chain
    python recipes/touch.py reward=r_cart protocol=P2 seed=1    # a baseline (needs no stage 0-2)
    python recipes/touch.py touch.batch_size=64 stage1.total_frames=48000 budget=paper
    python recipes/touch.py -m reward=r_cam,r_cart protocol=P1,P2 seed=0,1,2   # a grid (local processes)
    python recipes/touch.py --help                              # every field, with its source

Stages (paper §III; each a cached, resumable library function in ``stagewise_trl.stages``, chained by
``stagewise_trl.stages.chain.run_chain``, whose ``TouchRecipeConfig`` this command line fills):
  0  autoencoder of the object-free scene                   stages.autoencoder.run           stage0.*
  1  object fixation from pixels (eq. 6)                     stages.fixation.run_object_fixation   stage1.*
  2  hand fixation from pixels (eq. 7), D and f_η            stages.fixation.run_hand_fixation     stage2.*
  q_fix  stage 1's policy fixating the ball, then the detector servo  stages.qfix.compute_q_fix   q_fix_*
  3  touching with r_cam / r_cam_oracle / r_cart / r_sparsePen   stages.touch.run_touch       touch.*

Only r_cam needs stages 0-2. They live in ``<out_dir>/seed<seed>/stages``, shared by every run of that
seed (a grid trains them once per seed: the stage cache is locked, a second run waits for the first);
stage 3 lives in ``<out_dir>/seed<seed>/<reward>_<protocol>_<algorithm>``. Every stage's artifact is
reused when its configuration matches; a killed run (even with SIGKILL) continues where it stopped
when the same command is run again. The result: ``summary.json``, the stage-3 ``results.json`` and
``touch_curve.png`` in the run's folder, and the test success printed at the end.
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
from stagewise_trl.hydra_config import recipe
from stagewise_trl.stages.chain import BUDGET_HELP, TOUCH_RECIPE, TouchRecipeConfig
from stagewise_trl.stages.chain import run_chain as main

cli = recipe("touch", TouchRecipeConfig, description=__doc__ + "\n" + BUDGET_HELP, **TOUCH_RECIPE)(main)

if __name__ == "__main__":
    cli()
