"""Typed configs and recipes: overrides, unknown keys, `base:` inheritance, the resolved recipes."""

import json
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml

from moca3d_cli.cli import main
from moca3d_cli.commands import SECTIONS
from moca3d_cli.errors import MocaError
from moca3d_cli.recipe_loader import load_sections, parse_overrides, read_recipe, recipe_path
from moca3d_cli.stages.recipe import resolve_recipe


@dataclass
class Inner:
    lr: float = 1e-3
    layers: int = 2


@dataclass
class Outer:
    name: str = "x"
    inner: Inner = field(default_factory=Inner)


@dataclass
class Required:
    lr: float


def write(path, text):
    path.write_text(text)
    return path


def test_overrides_typed_and_nested():
    cfg = load_sections(None, ["o.inner.lr=3e-4", "o.inner.layers=4", "o.name=run"], {"o": Outer})["o"]
    assert cfg.inner.lr == 3e-4
    assert cfg.inner.layers == 4
    assert cfg.name == "run"
    assert parse_overrides(["a.b=1"]) == {"a": {"b": 1}}


def test_unknown_key_names_the_closest_valid_key():
    with pytest.raises(MocaError, match=r"unknown key 'o.inner.lrr' — did you mean 'o.inner.lr'\?"):
        load_sections(None, ["o.inner.lrr=1"], {"o": Outer})
    with pytest.raises(MocaError, match=r"unknown key 'train.lrr' — did you mean 'train.lr'\?"):
        load_sections("omni3d_paper", ["train.lrr=1"], {"train": SECTIONS["train"]})
    with pytest.raises(MocaError, match=r"unknown key 'o.zzz' \(valid: o.name, o.inner\)"):
        load_sections(None, ["o.zzz=1"], {"o": Outer})
    with pytest.raises(MocaError, match="unknown section 'trian' — did you mean 'train'"):
        load_sections(None, ["trian.lr=1"], {"train": Outer, "o": Outer})
    with pytest.raises(MocaError, match="this command reads o"):
        load_sections(None, ["train.lr=1"], {"o": Outer})


def test_wrong_type_rejected():
    with pytest.raises(MocaError, match="'o.inner.layers' must be an integer"):
        load_sections(None, ["o.inner.layers=abc"], {"o": Outer})


def test_a_key_the_recipe_forgets_is_one_clear_line(tmp_path):
    recipe = write(tmp_path / "r.yaml", "s: {}\n")
    with pytest.raises(MocaError, match=r"r.yaml: missing key 's.lr' \(the recipe must set it\)"):
        load_sections(recipe, None, {"s": Required})


def test_base_chain_merges_key_by_key(tmp_path):
    write(tmp_path / "a.yaml", "s: {lr: 1.0}\no: {name: a, inner: {lr: 0.5, layers: 3}}\n")
    write(tmp_path / "b.yaml", "base: a.yaml\no: {name: b}\n")
    c = write(tmp_path / "c.yaml", "base: b.yaml\ns: {lr: 2.0}\n")
    got = load_sections(c, None, {"s": Required, "o": Outer})
    assert got["s"].lr == 2.0, "the recipe's own value wins"
    assert got["o"].name == "b", "the nearer base wins over the farther"
    assert got["o"].inner == Inner(lr=0.5, layers=3), "keys no recipe changes come from the first base"


def test_a_mapping_value_replaces_the_bases_whole():
    cube = resolve_recipe("moca3d_cube")["train"]
    assert cube.lr_multipliers == {"moca.": 0.02}


def test_base_cycle_and_unknown_base_are_errors(tmp_path):
    write(tmp_path / "x.yaml", "base: y.yaml\n")
    y = write(tmp_path / "y.yaml", "base: x.yaml\n")
    with pytest.raises(MocaError, match="'base' chain is a cycle"):
        load_sections(y, None, {"o": Outer})
    bad = write(tmp_path / "bad.yaml", "base: no_such_recipe\n")
    with pytest.raises(MocaError, match=r"bad.yaml: 'base: no_such_recipe': recipe not found") as exc:
        load_sections(bad, None, {"o": Outer})
    assert "\n" not in str(exc.value)


def test_a_section_that_is_not_a_mapping_is_one_line(tmp_path):
    bad = write(tmp_path / "bad.yaml", "base: omni3d_paper\ntrain: 5\n")
    with pytest.raises(MocaError, match=r"bad.yaml: section 'train' must be a mapping of keys to values, got 5"):
        resolve_recipe(bad)
    assert main(["config", str(bad)]) == 1
    with pytest.raises(MocaError, match=r"'train' is a section; set its keys as train.KEY=VALUE"):
        resolve_recipe("omni3d_paper", ["train=5"])


def test_demo_and_cube_resolve_as_before_inheritance(reference):
    """demo.yaml and moca3d_cube.yaml became `base: omni3d_paper` + their changes; every section
    resolves as it did when they listed everything. Two changes are on purpose: the cube's
    augmentation is off (as the reference's train_cube.py builds its loader), and `loss.input_size`
    is gone (the loss reads the letterbox side from `model.input_size`, its one definition), as are
    `prepare.area_image_size` and `features.image_size` (prepare and cache-features read it too). The
    demo changed since for its pretrained backbone (issue 20)."""
    # The demo's network is at the paper's ratios on a 256 letterbox: 16-px tokens of the pretrained backbone (a
    # 16×16 grid fits a 2-core CPU), 64×64 heatmaps (4-px cells) and 3+3 transformer layers; 2 epochs of
    # fine-tuning the shipped demo model keep the demo within 4 min on a CPU 2x slower than the one that measured it.
    # The letterbox was 512 before; prepare's area rule is measured in the 512 frame whatever the side.
    demo = {"model": {"input_size": 256, "patch_size": 16, "heatmap_size": 64, "encoder_layers": 3,
                      "decoder_layers": 3}, "train": {"epochs": 2}}
    for name, intended in (("demo", demo), ("moca3d_cube", {"aug": {"enabled": False}})):
        before = yaml.safe_load((reference / "recipes" / f"{name}_resolved_before_base.yaml").read_text())
        now = resolve_recipe(name, as_dict=True)
        side = intended.get("model", {}).get("input_size", now["model"]["input_size"])
        assert before["loss"].pop("input_size") == 512 and now["model"]["input_size"] == side, name
        merged = [before.get("prepare", {}).pop("area_image_size", None), before["features"].pop("image_size")]
        assert {v for v in merged if v is not None} == {512}, name
        for section, values in before.items():
            expected = {**values, **intended.get(section, {})}
            # keys added since (new options) may join a section; every key that was there keeps its value
            assert {k: now[section].get(k) for k in expected} == expected, f"{name}: section {section}"


def test_paper_recipe_is_the_papers_data():
    paper = resolve_recipe("omni3d_paper")
    assert paper["prepare"].box_fill == "sam2"
    assert paper["prepare"].sam2_checkpoint == "sam2.1_hiera_large.pt"
    assert paper["train"].datasets == [], "empty = all six sources"
    assert paper["eval"].datasets == []
    three = resolve_recipe("omni3d_paper_3src")
    assert three["prepare"].box_fill == "none"
    assert three["train"].datasets == ["KITTI", "SUNRGBD", "Hypersim"]
    assert three["eval"].datasets == ["KITTI", "SUNRGBD", "Hypersim"]
    assert resolve_recipe("ablation_direct")["model"].head == "direct"
    assert resolve_recipe("ablation_no_box_prior")["model"].use_box_prior is False


PACKAGED = sorted(p.stem for p in recipe_path("omni3d_paper").parent.glob("*.yaml"))


def test_every_packaged_recipe_resolves():
    assert {"omni3d_paper", "demo", "demo_model", "moca3d_cube", "omni3d_paper_3src", "ablation_direct",
            "ablation_no_box_prior"} <= set(PACKAGED)
    own = {"demo": {"demo", "pretrain"}, "demo_model": {"demo", "pretrain", "demo_model"}}
    for name in PACKAGED:
        # a stage's own section (demo:, pretrain:, demo_model:) is there where the recipe has it
        assert set(resolve_recipe(name)) == set(SECTIONS) | own.get(name, set()), name


@pytest.mark.parametrize("name", PACKAGED)
def test_config_prints_every_section_a_packaged_recipe_has(capsys, name):
    assert main(["config", name]) == 0
    printed = yaml.safe_load(capsys.readouterr().out)
    assert set(read_recipe(name)[0]) <= set(printed), f"{name}: a section the recipe has is not printed"


def test_a_top_level_key_that_is_no_section_is_one_line(tmp_path, capsys):
    bad = write(tmp_path / "bad.yaml", "base: demo\ntrian:\n  lr: 1\n")
    assert main(["config", str(bad)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "bad.yaml: unknown recipe section 'trian' — did you mean 'train'" in err[0], err


def test_config_command_prints_the_resolved_recipe(capsys, tmp_path):
    assert main(["config", "omni3d_paper", "train.lr=1e-3"]) == 0
    text = capsys.readouterr().out
    printed = yaml.safe_load(text)
    again = write(tmp_path / "resolved.yaml", text)
    assert resolve_recipe(again, as_dict=True) == printed, "the printed recipe is itself a recipe for the same run"
    assert set(printed) == set(SECTIONS)
    assert printed["train"]["lr"] == 1e-3
    assert printed["prepare"]["box_fill"] == "sam2"
    assert printed["train"]["datasets"] == []
    assert main(["config", "demo", "train.lrr=1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].endswith("unknown key 'train.lrr' — did you mean 'train.lr'?"), err


def test_help_shows_the_commands_sections_and_the_global_flags(capsys):
    assert main(["--help"]) == 0
    root = capsys.readouterr().out
    for command in ("synth", "prepare", "cache-features", "train", "eval", "predict", "demo", "status", "config",
                    "model-info", "viz"):
        assert command in root, command
    assert "--quiet" in root
    assert "--debug" in root
    assert main(["eval", "--help"]) == 0
    help_eval = capsys.readouterr().out
    assert "eval.KEY=VALUE" in help_eval
    assert "train." not in help_eval, "eval's help names only the section it reads"
    assert "--quiet" in help_eval


def test_recipe_by_name_ignores_a_folder_of_that_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demo").mkdir()
    assert recipe_path("demo").name == "demo.yaml"
    assert recipe_path("demo").is_file()
    assert recipe_path("pipelines/omni3d_paper.yaml").is_file()
    with pytest.raises(MocaError, match="recipe not found"):
        recipe_path("nonexistent")


def test_eval_reads_its_recipe(small_pipeline, tmp_path):
    """`eval` used to build EvalConfig from code defaults, so its num_workers 0 beat the recipe's 2."""
    from moca3d_cli.data.samples import read_samples

    s = read_samples(small_pipeline.prepared, split="test")
    pred = write(tmp_path / "pred.jsonl", "".join(
        json.dumps({"ann_id": int(a), "bbox3d_cam": b.astype(float).tolist()}) + "\n"
        for a, b in zip(s.ann_id, s.bbox3d_cam, strict=True)))
    for recipe, workers in (("omni3d_paper", 2), ("demo", 0)):
        out = tmp_path / recipe
        args = ["--quiet", "eval", "--predictions", str(pred), "--prepared", str(small_pipeline.prepared),
                "--out", str(out)]
        assert main(args + (["--recipe", recipe] if recipe != "omni3d_paper" else [])) == 0
        params = json.loads((out / "manifest.json").read_text())["params"]
        assert params["num_workers"] == workers, recipe


def test_predict_and_demo_take_recipe_overrides(tmp_path, capsys):
    demo_out = tmp_path / "demo"
    demo_out.mkdir()
    (demo_out / "synth").mkdir()   # an earlier demo's: an override error must not clear it
    cases = [
        (["predict", str(tmp_path / "img.png"), "--box", "1,1,5,5", "--checkpoint", "c", "--backbone", "b",
          "--out", str(tmp_path / "p"), "predict.heatmapz=true"], "did you mean 'predict.heatmaps'?"),
        (["predict", str(tmp_path / "img.png"), "--box", "1,1,5,5", "--checkpoint", "c", "--backbone", "b",
          "--out", str(tmp_path / "p"), "train.lr=1"], "this command reads predict"),
        (["demo", "--out", str(demo_out), "trian.lr=1"], "did you mean 'train'?"),
        (["demo", "--out", str(demo_out), "--recipe", "omni3d_paper", "eval.splt=val"], "did you mean 'eval.split'?"),
    ]
    for args, needle in cases:
        assert main(["--quiet", *args]) == 1, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, (args, err)
        assert needle in err[0], (args, err)
    assert (demo_out / "synth").is_dir()


def test_the_override_grammar_is_unambiguous(tmp_path, monkeypatch):
    from moca3d_cli.commands import split_arguments

    monkeypatch.chdir(tmp_path)
    (tmp_path / "predict.min_score=0.9").write_text("a file named like an override")
    overrides, paths = split_arguments("predict", ["a.png", "predict.min_score=0.3", "./predict.min_score=0.9"],
                                       paths=True)
    # the same text is an override whether or not a file of that name exists; ./ makes it the file
    assert overrides == ["predict.min_score=0.3"] and paths == [Path("a.png"), Path("predict.min_score=0.9")]
    assert split_arguments("predict", ["predict.min_score=0.9"], paths=True) == (["predict.min_score=0.9"], [])
    with pytest.raises(MocaError, match=r"unknown recipe section 'predcit' — did you mean 'predict'\?; a file"):
        split_arguments("predict", ["predcit.min_score=1"], paths=True)
    with pytest.raises(MocaError, match="not an override of a recipe section"):
        split_arguments("eval", ["some/path"], paths=False)
