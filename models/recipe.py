"""One command from a clean checkout to a trained calibrator: a recipe file, run step by step.

A recipe (TOML, ``models/recipes/*.toml``) holds everything a run depends on:

    [train]                 TrainConfig fields every step shares (data size, priors, seeds, ...)
    [[step]]                one training run of one stage, from the previous step's checkpoint:
      stage = 1|2|3, epochs = N, optional w9 = ...
    [derive]                inference-time settings applied to the last step's weights
                            (``models.train.INIT_OVERRIDABLE``: no retraining)

``run_recipe`` trains each step in ``OUT/step<k>_stage<s>/`` (data in ``OUT/data`` unless told
otherwise), derives ``OUT/calibrator.pt`` and records the recipe in it: the file's text and
sha256, each step's config hash, seconds and validation numbers (``metrics["recipe"]``). An
interrupted run continues with ``resume``: finished steps are kept, the interrupted stage resumes
from its ``resume.pt``. Every source of randomness is seeded (``TrainConfig.seed``), so a rerun
on the same machine and thread count repeats the run.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import subprocess
import time
import tomllib
from dataclasses import asdict, dataclass, fields
from pathlib import Path

from models.losses import LossWeights
from models.train import (
    INIT_OVERRIDABLE,
    TrainConfig,
    _jsonable,
    derive_checkpoint,
    read_checkpoint,
    save_checkpoint,
    train,
    train_config_from_dict,
)
from ride.errors import ConfigError

log = logging.getLogger(__name__)

RECIPE_DIR = Path(__file__).parent / "recipes"
SHIPPED_RECIPE = RECIPE_DIR / "ride_calibrator.toml"
STEP_KEYS = frozenset({"stage", "epochs", "w9", "name"})
TOP_KEYS = frozenset({"name", "description", "train", "step", "derive"})
# TrainConfig fields a recipe may not set: where the data live and the run's own bookkeeping.
TRAIN_KEYS_FIXED = frozenset({"data_root", "epochs"})


@dataclass(frozen=True, slots=True)
class RecipeStep:
    stage: int
    epochs: int
    w9: float | None = None
    name: str = ""


@dataclass(frozen=True, slots=True)
class Recipe:
    name: str
    text: str
    train: dict
    steps: tuple[RecipeStep, ...]
    derive: dict

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()

    def train_config(self, data_root: str | Path, step: RecipeStep) -> TrainConfig:
        """The TrainConfig of one step: the defaults with the shared fields over them (nested
        tables merged key by key), this step's epochs at its stage (0 elsewhere) and its w9;
        built and checked as a checkpoint's config is (``models.train.train_config_from_dict``)."""
        d = _jsonable(asdict(TrainConfig()))
        for k, v in self.train.items():
            d[k] = {**d[k], **v} if isinstance(v, dict) and isinstance(d.get(k), dict) else v
        epochs = [0, 0, 0]
        epochs[step.stage - 1] = step.epochs
        d.update(data_root=str(data_root), epochs=epochs)
        if step.w9 is not None:
            d["weights"] = {**d["weights"], "w9": step.w9}
        return train_config_from_dict(d)


def parse_recipe(text: str, *, source: str = "recipe") -> Recipe:
    """A validated recipe; every problem is a ConfigError naming the key."""
    try:
        d = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML ({e})") from None
    unknown = set(d) - TOP_KEYS
    if unknown:
        raise ConfigError(f"{source}: unknown top-level keys {sorted(unknown)} (expected {sorted(TOP_KEYS)})")
    train_kw = d.get("train", {})
    allowed = {f.name for f in fields(TrainConfig)} - TRAIN_KEYS_FIXED
    bad = set(train_kw) - allowed
    if bad:
        raise ConfigError(f"{source}: [train] keys {sorted(bad)} are not recipe settings (allowed: {sorted(allowed)})")
    wkeys = {f.name for f in fields(LossWeights)}
    if set(train_kw.get("weights", {})) - wkeys:
        raise ConfigError(f"{source}: [train.weights] unknown {sorted(set(train_kw['weights']) - wkeys)}")
    raw_steps = d.get("step", [])
    if not raw_steps:
        raise ConfigError(f"{source}: no [[step]]")
    steps = []
    for i, s in enumerate(raw_steps):
        bad = set(s) - STEP_KEYS
        if bad:
            raise ConfigError(f"{source}: step {i + 1}: unknown keys {sorted(bad)} (expected {sorted(STEP_KEYS)})")
        stage, epochs = s.get("stage"), s.get("epochs")
        if stage not in (1, 2, 3):
            raise ConfigError(f"{source}: step {i + 1}: stage must be 1, 2 or 3, got {stage!r}")
        if not isinstance(epochs, int) or isinstance(epochs, bool) or epochs < 1:
            raise ConfigError(f"{source}: step {i + 1}: epochs must be an int >= 1, got {epochs!r}")
        w9 = s.get("w9")
        if w9 is not None and not (isinstance(w9, int | float) and w9 >= 0):
            raise ConfigError(f"{source}: step {i + 1}: w9 must be a number >= 0, got {w9!r}")
        if i == 0 and stage != 1:
            raise ConfigError(f"{source}: step 1 must be stage 1 (a recipe starts from scratch)")
        if i > 0 and stage < steps[-1].stage:
            raise ConfigError(f"{source}: step {i + 1}: stage {stage} after stage {steps[-1].stage}")
        steps.append(RecipeStep(stage, epochs, None if w9 is None else float(w9), str(s.get("name", ""))))
    derive = dict(d.get("derive", {}))
    bad = set(derive) - set(INIT_OVERRIDABLE)
    if bad:
        raise ConfigError(f"{source}: [derive] keys {sorted(bad)} (only {sorted(INIT_OVERRIDABLE)})")
    r = Recipe(str(d.get("name", Path(source).stem)), text, train_kw, tuple(steps), derive)
    for s in r.steps:  # every step's TrainConfig must build (its own validation names the field)
        try:
            r.train_config("data", s)
        except TypeError as e:
            raise ConfigError(f"{source}: {e}") from None
    return r


def load_recipe(path: str | Path) -> Recipe:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise ConfigError(f"recipe {path}: cannot be read ({e.strerror})") from None
    return parse_recipe(text, source=str(path))


def _git_commit() -> str | None:
    try:
        r = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=10
        )
    except (OSError, subprocess.TimeoutExpired):
        return None
    return r.stdout.strip() or None if r.returncode == 0 else None


def _step_dir(out: Path, k: int, step: RecipeStep) -> Path:
    return out / f"step{k + 1}_stage{step.stage}"


def run_recipe(
    recipe: Recipe, out_dir: str | Path, *, data_root: str | Path | None = None, resume: bool = False
) -> dict:
    """Train every step of ``recipe`` in order and derive ``OUT/calibrator.pt`` (with the recipe
    recorded in it) and ``OUT/train_log.json``. Returns {"checkpoint", "log", "steps"}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(data_root) if data_root is not None else out / "data"
    (out / "recipe.toml").write_text(recipe.text)
    prev: Path | None = None
    done = []
    epochs_log = []
    t_all = time.perf_counter()
    for k, step in enumerate(recipe.steps):
        d = _step_dir(out, k, step)
        cfg = recipe.train_config(data, step)
        final = d / f"stage{step.stage}.pt"
        t0 = time.perf_counter()
        if resume and final.is_file() and not (d / "resume.pt").is_file():
            stored = read_checkpoint(final)["train_config"]
            if _jsonable(stored) != _jsonable(asdict(cfg)):
                raise ConfigError(
                    f"recipe step {k + 1}: {final} was trained with another configuration than this "
                    "recipe's; resume only the run that made it, or start in another folder"
                )
            log.info("recipe step %d (stage %d): done, kept", k + 1, step.stage)
        else:
            if d.exists() and not resume:
                shutil.rmtree(d)
            log.info(
                "recipe step %d/%d: stage %d, %d epochs%s",
                k + 1,
                len(recipe.steps),
                step.stage,
                step.epochs,
                "" if step.w9 is None else f", w9 = {step.w9:g}",
            )
            train(step.stage, cfg, d, resume=resume, init_checkpoint=prev)
        ck = read_checkpoint(final)
        entries = json.loads((d / "train_log.json").read_text())["epochs"] if (d / "train_log.json").is_file() else []
        for e in entries:
            epochs_log.append({**e, "recipe_step": k + 1})
        done.append(
            {
                "step": k + 1,
                "name": step.name,
                "stage": step.stage,
                "epochs": step.epochs,
                "w9": cfg.weights.w9,
                "config_hash": ck["config_hash"],
                "seconds": sum(float(e.get("seconds", 0.0)) for e in entries) or time.perf_counter() - t0,
                "val": ck["metrics"].get("val"),
            }
        )
        prev = final
    assert prev is not None
    final_path = out / "calibrator.pt"
    derive_checkpoint(prev, final_path, **recipe.derive) if recipe.derive else shutil.copyfile(prev, final_path)
    ck = read_checkpoint(final_path)
    record = {
        "name": recipe.name,
        "sha256": recipe.sha256,
        "text": recipe.text,
        "git_commit": _git_commit(),
        "steps": done,
        "derive": _jsonable(recipe.derive),
        "seconds_total": sum(s["seconds"] for s in done),
    }
    ck["metrics"] = {**ck["metrics"], "recipe": record}
    save_checkpoint(ck, final_path)
    log_path = out / "train_log.json"
    log_path.write_text(
        json.dumps(
            {
                "recipe": {k: v for k, v in record.items() if k != "text"},
                "recipe_text": recipe.text,
                "train_config": _jsonable(asdict(recipe.train_config(data, recipe.steps[-1]))),
                "epochs": epochs_log,
            },
            indent=1,
        )
    )
    log.info(
        "recipe %s: %s (%.0f s of epochs, %.0f s in all)",
        recipe.name,
        final_path,
        record["seconds_total"],
        time.perf_counter() - t_all,
    )
    return {"checkpoint": str(final_path), "log": str(log_path), "steps": done}


REPO = Path(__file__).resolve().parents[1]
SHIPPED_CHECKPOINT = REPO / "models" / "checkpoints" / "ride_calibrator.pt"
SHIPPED_GRAPHS = REPO / "ride" / "artifacts" / "calibrator"


def ship(result: dict, *, checkpoint: Path = SHIPPED_CHECKPOINT, graphs: Path = SHIPPED_GRAPHS) -> list[Path]:
    """Install a recipe run (``run_recipe``'s result) as the shipped calibrator: the checkpoint
    and its train log beside it, and the ONNX export at every default working size
    (``export.calibrator.export_calibrator_set``, parity-checked). Returns the paths written."""
    from export.calibrator import DEFAULT_SIZES, export_calibrator_set

    checkpoint.parent.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(result["checkpoint"], checkpoint)
    train_log = checkpoint.with_suffix(".train_log.json")
    shutil.copyfile(result["log"], train_log)
    try:  # the manifests name the checkpoint as the repository does
        named = checkpoint.resolve().relative_to(REPO)
    except ValueError:
        named = checkpoint
    cwd = Path.cwd()
    try:
        os.chdir(REPO)
        export_calibrator_set(named, graphs, sizes=DEFAULT_SIZES)
    finally:
        os.chdir(cwd)
    return [checkpoint, train_log, graphs]


__all__ = [
    "Recipe",
    "RecipeStep",
    "SHIPPED_CHECKPOINT",
    "SHIPPED_RECIPE",
    "load_recipe",
    "parse_recipe",
    "run_recipe",
    "ship",
]
