"""`moca3d train`: fit MoCA3D on cached features (prepared + features artifacts -> runs/train/NAME/).

The rooms: `train_recipe` (the recipe's sections, loading and checks), `plan` (batch/accumulation plan,
train/val subsets, loaders), `loop` (the model, optimizer and epochs) and `rundir` (everything the run
folder holds: config.yaml, results.csv, plots, TensorBoard, checkpoints and the resume state, manifest).

The run directory is written in place and resumes: every epoch appends a row to `results.csv`,
redraws `plots/`, writes `checkpoints/last.safetensors` (weights, reference key names) and then
`checkpoints/last.state.pt` (everything else needed to continue: optimizer, scheduler, scaler, EMA,
RNG of every rank, sampler, epoch) — the state file is the commit point. `best.safetensors` holds
the better of EMA and online weights by validation PAG_uv. `manifest.json` comes last, when the
schedule is complete. Under `torchrun` every rank trains on its shard of each epoch; rank 0 writes.

`train.task: cube` fine-tunes MoCA3D-Cube instead (model/cube.py, model/cube_loss.py): the network of the
`--init` checkpoint (its architecture, the recipe's training behaviour) with the Cube adapter on top,
trained on the Cube loss only; checkpoints hold both (the adapter under `cube.`), and the best one is
picked by validation IoU3D of the parametric box.
"""

from .loop import run_train, run_train_command
from .rundir import BEST_WEIGHTS, LAST_STATE, LAST_WEIGHTS, read_results
from .train_recipe import SECTIONS, TrainRecipe, checked_recipe, default_out, load_recipe, resolve_run, resume_recipe

__all__ = ["BEST_WEIGHTS", "LAST_STATE", "LAST_WEIGHTS", "SECTIONS",
           "TrainRecipe", "checked_recipe", "default_out", "load_recipe",
           "read_results", "resolve_run", "resume_recipe", "run_train", "run_train_command"]
