"""`moca3d train-demo-model`: the MoCA3D network that `moca3d demo` fine-tunes, trained once, for hours.

A demo's two minutes cannot buy the training the method needs, and need not: the network is trained
once on synthetic scenes the demo never sees (seeds >= 1000; the demo refuses them) and shipped in
`moca3d_cli/weights/` (OUT/demo_model.safetensors and OUT/report.json renamed), as detectors ship their
small checkpoints. The recipe `pipelines/demo_model.yaml` (`demo_model:` its data, `train:` its schedule,
`model:` the demo's network) and this command reproduce it from scratch:

  OUT/synth/      moca3d synth (demo_model.images, seed demo_model.seed)
  OUT/prepared/   moca3d prepare (the recipe's prepare section and letterbox)
  OUT/features/   moca3d cache-features with the shipped demo backbone
  OUT/train/      moca3d train (resumes from its last epoch)
  OUT/demo_model.safetensors, OUT/report.json   the best weights; sha256, the command, the CPU, CPU seconds,
                  and per-epoch losses and validation metrics

`--resume` continues after any stop: every finished artifact is kept, training resumes from its last state.
"""

from __future__ import annotations

import dataclasses
import platform
import shutil
from pathlib import Path

from ..artifacts.provenance import sha256_file, shipped_file
from ..artifacts.writers import atomic_path, write_json
from ..config.demo import MIN_SEED, DemoModelConfig
from ..console import log
from ..data.synth_scenes import OMNI3D_DIR, SynthConfig, write_synth
from ..errors import MocaError
from .pretrain_backbone import shipped_backbone

RECIPE = "demo_model"
WEIGHTS_FILE = "demo_model.safetensors"
REPORT_FILE = "report.json"
SHIPPED_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / WEIGHTS_FILE
SHIPPED_REPORT = SHIPPED_WEIGHTS.with_suffix(".json")
# CI: the same path end to end, tiny (it learns nothing useful).
QUICK = ("demo_model.images=40", "train.epochs=1", "train.epoch_length=32", "train.val_samples=16")


def shipped_model() -> tuple[Path, dict]:
    """The packaged demo model and its report, after checking the file's sha256 against the report."""
    return shipped_file(SHIPPED_WEIGHTS, SHIPPED_REPORT, "the packaged demo model is missing (reinstall moca3d, or run "
                        "`moca3d train-demo-model` and use demo.init=none meanwhile)")


def cpu_name() -> str:
    """The processor's model name (what a time figure was measured on)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _data(cfg: DemoModelConfig, sections: dict, recipe, out: Path) -> tuple[Path, Path]:
    """synth -> prepared -> features under `out`, each skipped where a finished one is there."""
    from .cache_features import run_cache_features
    from .prepare import run_prepare

    synth, prepared, features = out / "synth", out / "prepared", out / "features"
    if not (synth / OMNI3D_DIR / "stats.json").is_file():
        write_synth(SynthConfig(images=cfg.images, seed=cfg.seed), synth, overwrite=True)
    if not (prepared / "manifest.json").is_file():
        run_prepare(sections["prepare"], [synth / OMNI3D_DIR], synth, prepared,
                    letterbox_px=recipe.model.input_size, source=f"recipe {RECIPE}", overwrite=True)
    if not (features / "manifest.json").is_file():
        backbone, _ = shipped_backbone()
        # fp32 and no workers: on a CPU the tiny backbone is faster without either.
        run_cache_features(prepared, backbone, features,
                           dataclasses.replace(sections["features"], batch_size=8, num_workers=0, dtype="fp32",
                                               device="cpu"), resume=features.exists())
    return prepared, features


def _setup(recipe_name: str, given: list[str]):
    """The recipe's training sections and its demo_model/prepare/features sections, with `given` overrides."""
    from ..commands import load
    from .train import checked_recipe

    sections = load("train-demo-model", recipe_name, list(given))
    recipe = checked_recipe(sections, recipe_name)
    if sections["demo_model"].seed < MIN_SEED:
        raise MocaError(f"demo_model.seed {sections['demo_model'].seed} must be >= {MIN_SEED} (seeds below are the "
                        f"demo's scenes)")
    return recipe, sections


def export_model(out: Path, recipe_name: str = RECIPE, given: list[str] | None = None, command: str = "") -> dict:
    """OUT/demo_model.safetensors (the run's best weights so far) and OUT/report.json; also mid-run, while
    `train` goes on (a snapshot: `epochs_done` < `epochs_planned`)."""
    from .train import BEST_WEIGHTS, read_results

    recipe, sections = _setup(recipe_name, list(given or []))
    out, run = Path(out), Path(out) / "train"
    weights = out / WEIGHTS_FILE
    with atomic_path(weights) as tmp:
        shutil.copyfile(run / BEST_WEIGHTS, tmp)
    history = read_results(run / "results.csv")
    report = {"sha256": sha256_file(weights), "bytes": weights.stat().st_size, "recipe": recipe_name,
              "data": dataclasses.asdict(sections["demo_model"]), "backbone_sha256": shipped_backbone()[1]["sha256"],
              "command": command, "cpu": cpu_name(), "epochs_done": len(history),
              "epochs_planned": recipe.train.epochs,
              "train_cpu_s": sum(float(r["cpu_s"]) for r in history),
              "train_wall_s": sum(float(r["seconds"]) for r in history), "history": history,
              "what": "MoCA3D (the demo recipe's network) trained on moca3d synth scenes of seed "
                      f"{sections['demo_model'].seed}; features of the shipped demo backbone (not DINOv3)"}
    write_json(out / REPORT_FILE, report)
    log(f"demo model: {weights} ({report['bytes']} bytes, sha256 {report['sha256']}), epoch {len(history)}"
        f"/{recipe.train.epochs}")
    return report


def run_demo_model(out: Path, *, resume: bool = False, quick: bool = False, recipe_name: str = RECIPE,
                   overrides: list[str] | None = None) -> dict:
    """Build (or continue) the demo model in `out`; returns the report (which records the command that makes it)."""
    from .train import LAST_STATE, read_results, run_train

    given = (list(QUICK) if quick else []) + list(overrides or [])
    recipe, sections = _setup(recipe_name, given)
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not resume:
        raise MocaError(f"{out}: not empty; pass --resume to continue the run there, or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    prepared, features = _data(sections["demo_model"], sections, recipe, out)
    run = out / "train"
    done = (run / "manifest.json").is_file() and len(read_results(run / "results.csv")) >= recipe.train.epochs
    if not done:        # a finished run is only exported again (a larger train.epochs trains on)
        run_train(recipe, prepared, features, run, resume=(run / LAST_STATE).is_file())
    command = " ".join(["moca3d train-demo-model", f"--out {out}", *["--quick"] * quick,
                        *([f"--recipe {recipe_name}"] * (recipe_name != RECIPE)), *(overrides or [])])
    return export_model(out, recipe_name, given, command)
