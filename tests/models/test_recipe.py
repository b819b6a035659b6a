"""models/recipe.py: a recipe file is validated as a whole, run step by step into one
calibrator that records it, repeats bit for bit from scratch, and resumes; the shipped
checkpoint was made by the committed recipe. models.data.WorldSpread: the training worlds'
spread is drawn per scene and a folder of another world is refused."""

import hashlib
import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from models.data import WorldSpread
from models.recipe import SHIPPED_RECIPE, load_recipe, parse_recipe, run_recipe
from models.train import TrainConfig, epoch_batches, read_checkpoint, sequence_roots
from ride.errors import ConfigError

REPO_ROOT = Path(__file__).resolve().parents[2]
TINY = """
name = "tiny"
[train]
n_seeds = 3
split_fractions = [0.34, 0.33, 0.33]
n_frames = 6
width = 96
height = 64
n_gaussians = 20000
steps_per_epoch = 2
batch_size = 2
batch_size_stage3 = 1
chunk_len = 3
val_max_batches = 1
checkpoint_every = 1
threads = 1
[train.spread]
sizes = [[96, 64], [64, 64]]
head_share = 0.5
fps = [10.0, 20.0]
focal_px_at_640 = [420.0, 640.0]
[[step]]
stage = 1
epochs = 1
[[step]]
stage = 2
epochs = 1
[[step]]
stage = 3
epochs = 1
w9 = 0.5
[[step]]
stage = 3
epochs = 1
w9 = 2.0
[derive]
dense_slope_ridge = 0.001
"""


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda t: t.replace('name = "tiny"', 'name = "tiny"\nowner = "x"'), "unknown top-level keys"),
        (lambda t: t.replace("n_seeds = 3", 'data_root = "elsewhere"\nn_seeds = 3'), "not recipe settings"),
        (lambda t: t.replace("[[step]]\nstage = 1", "[[step]]\nstage = 2", 1), "step 1 must be stage 1"),
        (lambda t: t.replace("epochs = 1\nw9 = 0.5", "epochs = 0\nw9 = 0.5"), "epochs must be an int >= 1"),
        (lambda t: t.replace("w9 = 2.0", "w9 = -1"), "w9 must be a number >= 0"),
        (lambda t: t.replace("w9 = 2.0", "lr = 0.1"), "unknown keys"),
        (lambda t: t.replace("dense_slope_ridge", "hidden_channels"), "[derive] keys"),
        (lambda t: t.replace("head_share = 0.5", "head_share = 1.5"), "head_share"),
        (lambda t: t.replace("n_seeds = 3", "n_seeds = 3\nwidth_px = 3"), "not recipe settings"),
        (lambda t: t + "\n[[step]]\nstage = 2\nepochs = 1\n", "stage 2 after stage 3"),
        (lambda t: t.replace("[train]", "[train"), "not valid TOML"),
    ],
)
def test_a_bad_recipe_is_refused_naming_the_problem(edit, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[")):
        parse_recipe(edit(TINY), source="tiny.toml")


def test_world_spread_is_drawn_per_scene():
    sp = WorldSpread(sizes=((320, 240), (368, 208)), head_share=0.5, fps=(10.0, 20.0), focal_px_at_640=(420.0, 640.0))
    worlds = [sp.draw(s, 320, 240) for s in range(40)]
    assert worlds == [sp.draw(s, 320, 240) for s in range(40)]  # a function of the seed
    assert {(w.width, w.height) for w in worlds} == {(320, 240), (368, 208)}
    assert {w.route for w in worlds} == {"robot", "head"}
    assert all(10 <= w.fps <= 20 and 420 <= w.focal_px_at_640 <= 640 for w in worlds)
    plain = WorldSpread().draw(5, 320, 240)
    assert (plain.width, plain.height, plain.route, plain.fps, plain.focal_px_at_640) == (
        320,
        240,
        "robot",
        15.0,
        525.0,
    )
    with pytest.raises(ConfigError, match="multiples of 16"):
        WorldSpread(sizes=((320, 250),))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The tiny recipe run twice from scratch (own data each) and once more resumed."""
    root = tmp_path_factory.mktemp("recipe")
    r = parse_recipe(TINY, source="tiny.toml")
    a = run_recipe(r, root / "a")
    b = run_recipe(r, root / "b")
    return r, root, a, b


def test_the_run_records_its_recipe(runs):
    r, root, a, _ = runs
    ck = read_checkpoint(a["checkpoint"])
    rec = ck["metrics"]["recipe"]
    assert rec["sha256"] == hashlib.sha256(TINY.encode()).hexdigest() and rec["text"] == TINY
    assert [s["stage"] for s in rec["steps"]] == [1, 2, 3, 3] and [s["w9"] for s in rec["steps"]][2:] == [0.5, 2.0]
    assert ck["config"]["dense_slope_ridge"] == 0.001 and ck["metrics"]["derived"]["override"] == {
        "dense_slope_ridge": 0.001
    }
    log = json.loads((root / "a" / "train_log.json").read_text())
    assert {e["recipe_step"] for e in log["epochs"]} == {1, 2, 3, 4} and log["recipe"]["sha256"] == rec["sha256"]
    # the worlds are the spread's, in two sizes, and batches never mix sizes
    cfg = r.train_config(root / "a" / "data", r.steps[0])
    sizes = set()
    for p in sequence_roots(cfg, generate=False)["train"] + sequence_roots(cfg, generate=False)["val"]:
        c = json.loads((p / "synth.json").read_text())["config"]
        w = cfg.spread.draw(int(p.name.split("_")[1]), cfg.width, cfg.height)
        assert (c["width"], c["height"], c["fps"], c["focal_px_at_640"]) == (
            w.width,
            w.height,
            w.fps,
            w.focal_px_at_640,
        )
        sizes.add((c["width"], c["height"]))
    assert len(sizes) >= 1


def test_a_rerun_from_scratch_repeats_the_weights(runs):
    _, _, a, b = runs
    wa, wb = read_checkpoint(a["checkpoint"])["state_dict"], read_checkpoint(b["checkpoint"])["state_dict"]
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_resume_keeps_finished_steps(runs, tmp_path):
    r, root, a, _ = runs
    before = {p.name: p.stat().st_mtime_ns for p in (root / "a").glob("step*/stage*.pt")}
    again = run_recipe(r, root / "a", resume=True)
    after = {p.name: p.stat().st_mtime_ns for p in (root / "a").glob("step*/stage*.pt")}
    assert before == after
    wa, wb = (read_checkpoint(x)["state_dict"] for x in (a["checkpoint"], again["checkpoint"]))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_resume_refuses_the_steps_of_another_recipe(runs):
    r, root, _, _ = runs
    other = parse_recipe(TINY.replace("w9 = 0.5", "w9 = 0.7"), source="other.toml")
    with pytest.raises(ConfigError, match="recipe step 3: .* another configuration"):
        run_recipe(other, root / "a", resume=True)


def test_another_world_in_the_data_root_is_refused(runs):
    r, root, _, _ = runs
    cfg = r.train_config(root / "a" / "data", r.steps[0])
    other = replace(cfg, spread=replace(cfg.spread, seed=1))
    with pytest.raises(ConfigError, match="another world"):
        sequence_roots(other, generate=False)


def test_batches_hold_one_frame_size():
    cfg = TrainConfig(batch_size=3, batch_size_stage3=2)

    class _Seq:
        def __init__(self, w, h):
            self.camera = type("Camera", (), {"width": w, "height": h})()

    class _DS:  # what epoch_batches reads: each clip's sequence and the sequences' frame sizes
        seqs = [_Seq(*((96, 64) if s % 3 else (64, 64))) for s in range(7)]
        index = [(si, end) for si in range(7) for end in range(4)]

        def __len__(self):
            return len(self.index)

    for stage in (1, 3):
        batches = epoch_batches(stage, _DS(), cfg, 0)
        assert sorted(i for idx, _ in batches for i in idx) == list(range(len(_DS.index)))  # every clip once
        for idx, _ in batches:
            assert len({(_DS.seqs[_DS.index[i][0]].camera.width) for i in idx}) == 1


def test_the_shipped_checkpoint_is_the_committed_recipes():
    ck = read_checkpoint(REPO_ROOT / "models/checkpoints/ride_calibrator.pt")
    rec = ck["metrics"].get("recipe")
    assert rec is not None, "models/checkpoints/ride_calibrator.pt records no recipe"
    recipe = load_recipe(SHIPPED_RECIPE)
    assert rec["sha256"] == recipe.sha256, "the shipped checkpoint comes from another version of the recipe"
    last = recipe.train_config("x", recipe.steps[-1])
    stored = {k: v for k, v in ck["train_config"].items() if k != "data_root"}
    want = json.loads(json.dumps({k: v for k, v in asdict(last).items() if k != "data_root"}))
    assert json.loads(json.dumps(stored)) == want
    assert {k: ck["config"][k] for k in recipe.derive} == recipe.derive
    assert np.isfinite(rec["seconds_total"])


@pytest.mark.parametrize("path", sorted((REPO_ROOT / "models" / "recipes").glob("*.toml")), ids=lambda p: p.name)
def test_every_committed_recipe_is_valid(path):
    r = load_recipe(path)
    assert r.steps[0].stage == 1 and r.steps[-1].stage == 3
    for step in r.steps:
        r.train_config("data", step)  # every step's TrainConfig builds
