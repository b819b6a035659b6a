"""Staged training of the calibrator (§3.3, §4.1) and its strict, versioned checkpoints.

    Stage 1  reliability η                        L1 = w1 L_gate + w2 L_hold            (Eq. 18)
    Stage 2  encoder + spatial decoder             L2 = w2..w6 terms, α_obs as global    (Eq. 19)
    Stage 3  global memory + temporal module       L3 over 5-frame TBPTT chunks          (Eq. 20)

Frozen modules are frozen by ``requires_grad=False`` and only the trainable parameters go to
AdamW (lr 1e-3). Stage 3 carries ``CalibratorState`` across the contiguous chunks of a
sequence and detaches every state tensor at each chunk boundary (truncated BPTT). Training
data are ``ride synth`` sequences in ``TrainConfig.data_root`` (generated when missing), split
scene-disjoint by ``models.data.split_seeds``; the test split is never generated or read here.

Files in ``out_dir``: ``stage{1,2,3}.pt`` (final checkpoint of each stage), ``calibrator.pt``
(after stage 3), ``resume.pt`` (every ``checkpoint_every`` steps, with optimizer state, epoch
and step) and ``train_log.json`` (one summary per epoch).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from models import losses as L
from models.calibrator import CalibratorConfig, RideCalibrator
from models.data import (
    TGM_CORRESPONDENCES,
    ChunkCaseConfig,
    ClipConfig,
    ClipDataset,
    PriorMixConfig,
    WorldSpread,
    clip_step_inputs,
    split_seeds,
)
from models.losses import LossWeights
from models.reliability import anchor_residuals
from models.scale_memory import cauchy_weights, scale_from_weights
from models.state import CalibratorState
from ride.errors import ConfigError

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
CHECKPOINT_KEYS = frozenset(
    {"format_version", "config", "train_config", "config_hash", "state_dict", "stage", "metrics"}
)
RESUME_KEYS = frozenset({"optimizer", "epoch", "epoch_step", "step", "log", "tbptt_state"})
STAGE_MODULES = {1: ("reliability",), 2: ("encoder", "spatial"), 3: ("memory", "temporal")}
MIN_SHARE = 0.5  # stage-3 cells count where at least this share of pixels has valid reference depth
MIN_FLOW_CONF = 0.5  # utility / TGM: flow confidence needed


@dataclass(frozen=True, slots=True, kw_only=True)
class TrainConfig:
    """Everything a training run depends on (hashed into each checkpoint)."""

    data_root: str = "runs/train_data"
    n_seeds: int = 12  # scenes 0..n−1, split scene-disjoint
    split_fractions: tuple[float, float, float] = (0.7, 0.15, 0.15)  # train / val / test (test unused here)
    split_shuffle_seed: int = 0
    n_frames: int = 40  # frames per generated sequence
    width: int = 320
    height: int = 240
    n_gaussians: int = 150_000
    epochs: tuple[int, int, int] = (2, 2, 2)  # per stage
    steps_per_epoch: int | None = None  # cap on batches per epoch (None = all clips)
    batch_size: int = 4  # clips per step (stages 1–2)
    batch_size_stage3: int = 2  # sequences per TBPTT step
    chunk_len: int = 5  # TBPTT chunk = clip length in stage 3
    tgm_correspondences: str = "flow"  # L_TGM pairs: input flow b_t | "reference" depth + poses
    lr: float = 1e-3
    weight_decay: float = 1e-2
    weights: LossWeights = field(default_factory=LossWeights)
    priors: PriorMixConfig = field(default_factory=PriorMixConfig)
    spread: WorldSpread = field(default_factory=WorldSpread)  # how the generated worlds differ
    model: CalibratorConfig = field(default_factory=CalibratorConfig)
    checkpoint_every: int = 50  # steps between resume checkpoints
    val_max_batches: int = 8
    seed: int = 0
    num_workers: int = 0
    threads: int = 2

    def __post_init__(self) -> None:
        for name in (
            "n_seeds",
            "n_frames",
            "width",
            "height",
            "n_gaussians",
            "batch_size",
            "batch_size_stage3",
            "chunk_len",
            "checkpoint_every",
            "val_max_batches",
            "threads",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"train.{name} must be an int >= 1, got {v!r}")
        if len(self.epochs) != 3 or any(not isinstance(e, int) or e < 0 for e in self.epochs):
            raise ConfigError(f"train.epochs must be 3 ints >= 0, got {self.epochs!r}")
        if self.steps_per_epoch is not None and (not isinstance(self.steps_per_epoch, int) or self.steps_per_epoch < 1):
            raise ConfigError(f"train.steps_per_epoch must be None or an int >= 1, got {self.steps_per_epoch!r}")
        if not (self.lr > 0 and self.weight_decay >= 0):
            raise ConfigError(f"train: lr > 0 and weight_decay >= 0, got {self.lr}, {self.weight_decay}")
        if self.n_frames < self.chunk_len:
            raise ConfigError(f"train.n_frames ({self.n_frames}) must be >= chunk_len ({self.chunk_len})")
        if self.tgm_correspondences not in TGM_CORRESPONDENCES:
            raise ConfigError(
                f"train.tgm_correspondences must be one of {TGM_CORRESPONDENCES}, got {self.tgm_correspondences!r}"
            )


# ------------------------------------------------------------------ config (de)serialisation


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def config_hash(config: dict, train_config: dict) -> str:
    """sha256 of the canonical JSON (sorted keys, no spaces, tuples as lists) of both configs."""
    blob = json.dumps(
        _jsonable({"config": config, "train_config": train_config}),
        sort_keys=True,
        separators=(",", ":"),
        allow_nan=False,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def _tuples(x):
    return tuple(_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


# Keys added to CalibratorConfig after checkpoints had been written without them, each with the
# value that reproduces how those checkpoints compute (a checkpoint written since carries the key).
CALIBRATOR_KEYS_ADDED = {
    "dense_slope_ridge": None,  # local-linear densified prompts
    "history_anchor_sigma": None,  # re-anchored depth-history cue
    "history_anchor_deadzone": 0.0,
}  # its dead zone


# Keys added to TrainConfig after checkpoints had been written without them, with the value
# those runs had.
TRAIN_KEYS_ADDED = {"spread": asdict(WorldSpread())}


def _with_added_keys(config: dict) -> dict:
    """A stored calibrator config with the ``CALIBRATOR_KEYS_ADDED`` it lacks filled in."""
    return {**{k: v for k, v in CALIBRATOR_KEYS_ADDED.items() if k not in config}, **config}


def _rebuild(cls, d: dict, what: str):
    """A frozen dataclass from its asdict form; unknown or missing keys are errors (except the
    ``CALIBRATOR_KEYS_ADDED`` of a calibrator config, filled with their old behaviour)."""
    if not isinstance(d, dict):
        raise ConfigError(f"{what}: expected a mapping, got {type(d).__name__}")
    if cls is CalibratorConfig:
        d = _with_added_keys(d)
    if cls is TrainConfig:
        d = {**{k: v for k, v in TRAIN_KEYS_ADDED.items() if k not in d}, **d}
    names = {f.name for f in fields(cls)}
    if set(d) != names:
        raise ConfigError(f"{what}: unknown keys {sorted(set(d) - names)}, missing keys {sorted(names - set(d))}")
    nested = {"weights": LossWeights, "priors": PriorMixConfig, "model": CalibratorConfig, "spread": WorldSpread}
    kw = {
        k: (_rebuild(nested[k], v, f"{what}.{k}") if k in nested and cls is TrainConfig else _tuples(v))
        for k, v in d.items()
    }
    return cls(**kw)


def train_config_from_dict(d: dict) -> TrainConfig:
    return _rebuild(TrainConfig, d, "train_config")


# ------------------------------------------------------------------ checkpoints


def make_checkpoint(
    model: RideCalibrator, config: TrainConfig, stage: int | str, metrics: dict | None = None, **resume
) -> dict:
    cfg, tcfg = asdict(model.config), asdict(config)
    ck = {
        "format_version": FORMAT_VERSION,
        "config": cfg,
        "train_config": tcfg,
        "config_hash": config_hash(cfg, tcfg),
        "state_dict": {k: v.detach().clone() for k, v in model.state_dict().items()},
        "stage": stage,
        "metrics": _jsonable(metrics or {}),
    }
    unknown = set(resume) - RESUME_KEYS
    if unknown:
        raise ConfigError(f"make_checkpoint: unknown resume keys {sorted(unknown)}")
    ck.update(resume)
    return ck


def save_checkpoint(ck: dict, path: str | Path) -> Path:
    """Atomic write (temp file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(ck, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | Path) -> dict:
    """Load and validate a checkpoint dict (format version, keys, config hash); no model built."""
    try:
        ck = torch.load(Path(path), map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError) as e:
        raise ConfigError(f"checkpoint {path}: cannot be read ({e})") from e
    if not isinstance(ck, dict):
        raise ConfigError(f"checkpoint {path}: not a checkpoint dict")
    if ck.get("format_version") != FORMAT_VERSION:
        raise ConfigError(f"checkpoint {path}: format_version {ck.get('format_version')!r}, expected {FORMAT_VERSION}")
    missing, unknown = CHECKPOINT_KEYS - set(ck), set(ck) - CHECKPOINT_KEYS - RESUME_KEYS
    if missing or unknown:
        raise ConfigError(f"checkpoint {path}: missing keys {sorted(missing)}, unknown keys {sorted(unknown)}")
    if config_hash(ck["config"], ck["train_config"]) != ck["config_hash"]:
        raise ConfigError(f"checkpoint {path}: config_hash does not match its config")
    return ck


def load_checkpoint(path: str | Path, *, return_dict: bool = False):
    """The calibrator of a checkpoint, strictly: format_version checked, the config rebuilt
    exactly (unknown or missing keys rejected, round trip identical), ``load_state_dict(strict=True)``.
    Raises ConfigError with the reason. Returns the model in eval mode (and the dict if asked)."""
    ck = read_checkpoint(path)
    cfg = _rebuild(CalibratorConfig, ck["config"], f"checkpoint {path}: config")
    stored = _with_added_keys(ck["config"])
    if _jsonable(asdict(cfg)) != _jsonable(stored):
        raise ConfigError(f"checkpoint {path}: config does not round-trip")
    model = RideCalibrator(cfg)
    try:
        model.load_state_dict(ck["state_dict"], strict=True)
    except RuntimeError as e:
        raise ConfigError(f"checkpoint {path}: state_dict does not match the config ({e})") from e
    model.eval()
    return (model, ck) if return_dict else model


# Config fields a stage may change when it starts from a checkpoint (no parameter shape depends on
# them), with the first stage whose modules they change: a frozen module keeps its training's value.
INIT_OVERRIDABLE = {
    "dense_slope_ridge": 2,  # densified prompts feed the spatial decoder (Stage 2)
    "history_anchor_sigma": 3,  # the depth-history cue feeds the temporal module (Stage 3)
    "history_anchor_deadzone": 3,
}


def load_init(
    path: str | Path, stage: int, *, fresh: bool = False, config_override: dict | None = None
) -> RideCalibrator:
    """The start of ``stage`` from an earlier stage's checkpoint: the modules of earlier stages
    (frozen from here on) must load exactly; the modules this or a later stage trains are loaded
    where a tensor's shape matches and keep their fresh initialisation otherwise (logged), so a
    changed temporal module can be trained from an existing Stage-2 checkpoint. With ``fresh``
    they all keep their initialisation, so a finished (Stage-3) checkpoint can start Stage 3 over
    (a w9 sweep from the shipped calibrator's frozen modules). ``config_override`` changes
    ``INIT_OVERRIDABLE`` fields of the checkpoint's config, only for a stage that trains the
    modules they affect."""
    ck = read_checkpoint(path)
    cfg = _rebuild(CalibratorConfig, ck["config"], f"checkpoint {path}: config")
    for k, v in (config_override or {}).items():
        if k not in INIT_OVERRIDABLE:
            raise ConfigError(f"load_init: {k!r} cannot be overridden (only {sorted(INIT_OVERRIDABLE)})")
        if getattr(cfg, k) != v and stage > INIT_OVERRIDABLE[k]:
            raise ConfigError(
                f"load_init: stage {stage} keeps the stage-{INIT_OVERRIDABLE[k]} modules of {path} "
                f"frozen, which were trained with {k}={getattr(cfg, k)!r}; cannot change it to {v!r}"
            )
        cfg = replace(cfg, **{k: v})
    model = RideCalibrator(cfg)
    later = {m for st, mods in STAGE_MODULES.items() if st >= stage for m in mods}
    own = model.state_dict()
    saved = ck["state_dict"]

    def trained_later(k: str) -> bool:
        return k.split(".")[0] in later

    init = [k for k, v in own.items() if trained_later(k) and (fresh or k not in saved or saved[k].shape != v.shape)]
    exact = {k: v for k, v in saved.items() if k not in init and not (fresh and trained_later(k))}
    try:
        missing, unknown = model.load_state_dict(exact, strict=False)
    except RuntimeError as e:
        raise ConfigError(f"checkpoint {path}: cannot start stage {stage} from it ({e})") from e
    stale = [k for k in unknown if not trained_later(k)]
    if [k for k in missing if k not in init] or stale:
        raise ConfigError(
            f"checkpoint {path}: cannot start stage {stage} from it (missing "
            f"{sorted(set(missing) - set(init))}, unknown {sorted(stale)})"
        )
    if init:
        log.info("stage %d from %s: freshly initialised %s", stage, path, init)
    return model


def derive_checkpoint(path: str | Path, out: str | Path, **override) -> Path:
    """A copy of checkpoint ``path`` with ``INIT_OVERRIDABLE`` config fields changed and the same
    weights (an inference-time choice, e.g. the densify of the shipped calibrator); the config
    hash is recomputed and ``metrics["derived"]`` records the source's hash and the change."""
    ck = read_checkpoint(path)
    for k in override:
        if k not in INIT_OVERRIDABLE:
            raise ConfigError(f"derive_checkpoint: {k!r} cannot be changed (only {sorted(INIT_OVERRIDABLE)})")
    base = _with_added_keys(ck["config"])
    cfg = asdict(replace(_rebuild(CalibratorConfig, base, f"checkpoint {path}: config"), **override))
    tcfg = dict(ck["train_config"])
    metrics = dict(ck["metrics"])
    metrics["derived"] = {
        "from_config_hash": ck["config_hash"],
        "override": _jsonable(override),
        "previous": metrics.get("derived"),
    }
    new = {**ck, "config": cfg, "train_config": tcfg, "config_hash": config_hash(cfg, tcfg), "metrics": metrics}
    return save_checkpoint(new, out)


# ------------------------------------------------------------------ data


def sequence_roots(config: TrainConfig, *, generate: bool = True) -> dict[str, list[Path]]:
    """{"train", "val"} → sequence folders ``data_root/seed_<s>``; missing ones are generated
    with ``ride.synth.generate_sequence`` when ``generate``, each with its world drawn from
    ``config.spread``. A folder made with another world (size, route, frame rate, focal length)
    is refused. Test seeds are not touched."""
    from ride.synth import generate_sequence

    splits = split_seeds(config.n_seeds, config.split_fractions, shuffle_seed=config.split_shuffle_seed)
    root = Path(config.data_root)
    out: dict[str, list[Path]] = {}
    for name in ("train", "val"):
        paths = []
        for s in tqdm(splits[name], desc=f"sequences ({name})", leave=False, disable=not generate):
            p = root / f"seed_{s}"
            world = config.spread.draw(s, config.width, config.height)
            if not (p / "synth.json").is_file():
                if not generate:
                    raise ConfigError(f"training sequence {p} is missing")
                log.info("generating %s (%s)", p, world)
                generate_sequence(
                    s,
                    p,
                    n_frames=config.n_frames,
                    width=world.width,
                    height=world.height,
                    fps=world.fps,
                    route=world.route,
                    focal_px_at_640=world.focal_px_at_640,
                    n_gaussians=config.n_gaussians,
                    progress=False,
                )
            _check_world(p, world, config.n_frames)
            paths.append(p)
        out[name] = paths
    return out


def _check_world(path: Path, world, n_frames: int) -> None:
    """The generated folder is the world the config asks for (ConfigError naming what differs)."""
    meta = json.loads((path / "synth.json").read_text())
    cfg = meta.get("config", {})
    have = {
        "width": cfg.get("width"),
        "height": cfg.get("height"),
        "fps": cfg.get("fps"),
        "focal_px_at_640": cfg.get("focal_px_at_640"),
        "n_frames": cfg.get("n_frames"),
    }
    want = {
        "width": world.width,
        "height": world.height,
        "fps": world.fps,
        "focal_px_at_640": world.focal_px_at_640,
        "n_frames": n_frames,
    }
    diff = {k: (have[k], want[k]) for k in want if have[k] is not None and have[k] != want[k]}
    from ride.synth.route import ROUTE_STYLES

    if "route" in cfg and _tuples(cfg["route"]) != _tuples(_jsonable(asdict(ROUTE_STYLES[world.route]))):
        diff["route"] = ("another route style", world.route)
    if diff:
        raise ConfigError(
            f"training sequence {path} was generated with another world ({diff}: have, want); "
            "use another data root or remove it"
        )


def make_dataset(stage: int, roots: list[Path], config: TrainConfig, *, seed: int, cases: bool = True) -> ClipDataset:
    """Single-frame clips for stages 1–2; contiguous chunks (stride = length) for stage 3, with
    the case mixture (outages, flicker, ...) unless ``cases`` is False (clean validation)."""
    if stage == 3:
        cc = ClipConfig(
            clip_len=config.chunk_len,
            clip_stride=config.chunk_len,
            chunks=ChunkCaseConfig() if cases else None,
            priors=config.priors,
            tgm_correspondences=config.tgm_correspondences,
        )
    else:
        cc = ClipConfig(clip_len=1, clip_stride=1, priors=config.priors)
    return ClipDataset(roots, cc, seed=seed)


def epoch_batches(
    stage: int, ds: ClipDataset, config: TrainConfig, epoch: int, *, shuffle: bool = True, seed: int | None = None
) -> list[tuple[list[int], bool]]:
    """The epoch's batches as (dataset indices, reset_state). Stages 1–2: shuffled clips.
    Stage 3: groups of ``batch_size_stage3`` sequences walked chunk by chunk in order; reset is
    True on each group's first chunk (a route boundary)."""
    rng = np.random.default_rng([config.seed if seed is None else seed, stage, epoch])
    # a batch holds one frame size: worlds of several sizes (TrainConfig.spread) are batched per
    # size; with one size this is the plain shuffled split
    size_of = [(q.camera.width, q.camera.height) for q in ds.seqs]
    sizes = sorted(set(size_of))
    if stage != 3:
        order = rng.permutation(len(ds)) if shuffle else np.arange(len(ds))
        B = config.batch_size
        if len(sizes) == 1:
            out = [([int(i) for i in order[k : k + B]], True) for k in range(0, len(order), B)]
        else:
            out = []
            for wh in sizes:
                mine = [int(i) for i in order if size_of[ds.index[i][0]] == wh]
                out += [(mine[k : k + B], True) for k in range(0, len(mine), B)]
            if shuffle:
                out = [out[i] for i in rng.permutation(len(out))]
    else:
        by_seq: dict[int, list[int]] = {}
        for i, (si, end) in enumerate(ds.index):
            by_seq.setdefault(si, []).append((end, i))
        seqs = sorted(by_seq)
        seqs = [seqs[i] for i in rng.permutation(len(seqs))] if shuffle else seqs
        B = config.batch_size_stage3
        groups = []
        for wh in sizes:  # in shuffled order within each size; one size: the shuffled list itself
            mine = [q for q in seqs if size_of[q] == wh]
            groups += [mine[g : g + B] for g in range(0, len(mine), B)]
        if len(sizes) > 1 and shuffle:
            groups = [groups[i] for i in rng.permutation(len(groups))]
        out = []
        for group in groups:
            chains = [[i for _, i in sorted(by_seq[s])] for s in group]
            n = min(len(c) for c in chains)
            out += [([c[k] for c in chains], k == 0) for k in range(n)]
    if config.steps_per_epoch is not None:
        out = out[: config.steps_per_epoch]
    return out


def _collate(ds: ClipDataset, idx: list[int]) -> dict[str, torch.Tensor]:
    return torch.utils.data.default_collate([ds[i] for i in idx])


# ------------------------------------------------------------------ per-stage losses


def set_trainable(model: RideCalibrator, stage: int) -> list[torch.nn.Parameter]:
    """requires_grad only on the stage's modules; returns their parameters."""
    for p in model.parameters():
        p.requires_grad_(False)
    params = []
    for name in STAGE_MODULES[stage]:
        for p in getattr(model, name).parameters():
            p.requires_grad_(True)
            params.append(p)
    return params


def stage1_loss(model: RideCalibrator, batch: dict, w: LossWeights, t: int = -1) -> tuple[torch.Tensor, dict, tuple]:
    """Eq. 18 on frame t of the batch: L1 = w1 L_gate + w2 L_hold with D = P·exp(α_obs) from
    the η-weighted robust scale (Eq. 5–7). Returns (loss, terms, (log D, valid))."""
    t = t % batch["image"].shape[1]
    x = clip_step_inputs(batch, t)
    c = model.config
    H, W = x.image.shape[-2:]
    res = anchor_residuals(x.prior, x.floor_mask, x.uv, x.z, x.pad)
    eta = model.reliability(x.uv, x.z, res, x.pad, (H, W))
    cw = cauchy_weights(res.r, res.valid, eta, c.mad_eps)
    alpha_obs, ok = scale_from_weights(res.r, cw, c.min_anchors)
    log_d = torch.log(x.prior) + alpha_obs.view(-1, 1, 1, 1)
    valid = ~x.floor_mask & ok.view(-1, 1, 1, 1)
    gate = L.loss_gate(eta, batch["inlier"][:, t], x.pad)
    hold = L.loss_hold(
        log_d, valid, batch["heldout_uv"][:, t], batch["heldout_z"][:, t], batch["heldout_pad"][:, t], ok
    )
    loss = w.w1 * gate + w.w2 * hold
    return loss, {"gate": gate.detach(), "hold": hold.detach()}, (log_d.detach(), valid)


def _frame_terms(log_d, valid, batch, t, x, frame_ok=None) -> dict[str, torch.Tensor]:
    log_gt, gt_ok = L.depth_target(batch["depth_gt"][:, t], batch["depth_valid"][:, t])
    return {
        "hold": L.loss_hold(
            log_d, valid, batch["heldout_uv"][:, t], batch["heldout_z"][:, t], batch["heldout_pad"][:, t], frame_ok
        ),
        "dense": L.loss_dense(log_d, valid, log_gt, gt_ok, frame_ok),
        "excl": L.loss_excl(log_d, valid, log_gt, gt_ok, x.uv, x.pad, frame_ok),
    }


def stage2_loss(model: RideCalibrator, batch: dict, w: LossWeights, t: int = -1) -> tuple[torch.Tensor, dict, tuple]:
    """Eq. 19 on frame t: log D = log P + α_obs + δ_sp (α_obs used directly as the global log
    scale: the step runs on a fresh state, so α_global = α_obs; δ_tmp is not part of stage 2).
    Depth terms only on frames with a valid scale observation."""
    t = t % batch["image"].shape[1]
    x = clip_step_inputs(batch, t)
    x.flow = None
    B, _, H, W = x.image.shape
    out, _ = model.step(x, model.init_state(B, H, W, device=x.image.device))
    ok = out.obs_valid
    log_d = torch.log(x.prior) + out.alpha_obs.view(-1, 1, 1, 1) + out.delta_sp
    valid = ~x.floor_mask & ok.view(-1, 1, 1, 1)
    terms = _frame_terms(log_d, valid, batch, t, x, ok)
    terms["smooth"] = L.loss_smooth(out.delta_sp, x.image)
    terms["reg"] = L.loss_abs_mean(out.delta_sp)
    loss = (
        w.w2 * terms["hold"]
        + w.w3 * terms["dense"]
        + w.w4 * terms["excl"]
        + w.w5 * terms["smooth"]
        + w.w6 * terms["reg"]
    )
    return loss, {k: v.detach() for k, v in terms.items()}, (log_d.detach(), valid)


class _Capture:
    """Forward hook keeping the temporal module's last TemporalOutput (for q_tmp)."""

    def __init__(self, module: torch.nn.Module):
        self.out = None
        self.handle = module.register_forward_hook(self._hook)

    def _hook(self, _m, _i, out):
        self.out = out

    def close(self):
        self.handle.remove()


def stage3_chunk(
    model: RideCalibrator, batch: dict, state: CalibratorState, w: LossWeights
) -> tuple[torch.Tensor, dict, CalibratorState, list[tuple]]:
    """Eq. 20 on one T-frame chunk starting from ``state`` (already detached by the caller).
    Returns (loss, terms, new state DETACHED for the next chunk, [(log D, valid)] per frame)."""
    T = batch["image"].shape[1]
    cap = _Capture(model.temporal)
    try:
        S, errs, preds = [], [], []
        acc = {k: [] for k in ("alpha", "proposal", "utility", "dtmp", "localmean", "drift")}
        parts = {k: [] for k in ("hold", "dense", "excl")}
        for t in range(T):
            x = clip_step_inputs(batch, t)
            had_prev = state.has_prev
            out, state = model.step(x, state)
            q_tmp = cap.out.q_tmp
            valid = out.valid
            log_d = torch.log(torch.where(valid, out.depth, 1.0))
            ft = _frame_terms(log_d, valid, batch, t, x)
            for k in parts:
                parts[k].append(ft[k])
            S.append(w.w2 * ft["hold"] + w.w3 * ft["dense"] + w.w4 * ft["excl"])
            log_gt, gt_ok = L.depth_target(batch["depth_gt"][:, t], batch["depth_valid"][:, t])
            log_p = torch.log(x.prior)
            a_star, a_ok = L.oracle_alpha(log_p, log_gt, gt_ok & ~x.floor_mask)
            acc["alpha"].append(L.loss_alpha(out.alpha_global, a_star, a_ok & out.valid.flatten(1).any(1)))
            base = (log_p + out.alpha_global.view(-1, 1, 1, 1) + out.delta_sp).detach()
            hw = tuple(q_tmp.shape[-2:])
            tgt, share = L.proposal_target(log_gt, base, gt_ok & valid, hw)
            init = (out.valid.flatten(1).any(1)).view(-1, 1, 1, 1)
            pm = (share >= MIN_SHARE) & init
            acc["proposal"].append(L.loss_proposal(q_tmp, tgt, pm))
            conf8 = F.adaptive_avg_pool2d(x.flow.confidence, hw)
            um = pm & (conf8 >= MIN_FLOW_CONF) & had_prev.view(-1, 1, 1, 1)
            ut = L.utility_target(tgt, (L.TEMPORAL_BOUND * torch.tanh(q_tmp)).detach())
            acc["utility"].append(L.loss_utility(out.gate, ut, um))
            acc["dtmp"].append(L.loss_abs_mean(out.delta_tmp))
            acc["localmean"].append(L.loss_localmean(out.delta_tmp))
            acc["drift"].append(L.loss_drift(out.drift))
            if "tgm_backward" in batch:  # reference correspondences (depth + poses), weight 1 where defined
                pair = (batch["tgm_backward"][:, t], batch["tgm_ok"][:, t].to(log_d.dtype))
            else:  # the input flow b_t, weighted by its confidence c_t
                pair = (x.flow.backward, x.flow.confidence)
            errs.append((log_d - log_gt, valid & gt_ok, pair))
            preds.append((log_d.detach(), valid))
        tgm = [
            L.loss_tgm(
                errs[t][0], errs[t - 1][0], errs[t][1], errs[t - 1][1], errs[t][2][0], errs[t][2][1], MIN_FLOW_CONF
            )
            for t in range(1, T)
        ]
    finally:
        cap.close()
    mean = lambda xs: torch.stack(xs).mean()  # noqa: E731
    terms = {"S_last": S[-1], "S_prev": mean(S[:-1]) if T > 1 else S[-1] * 0, "tgm": mean(tgm) if tgm else S[-1] * 0}
    terms.update({k: mean(v) for k, v in acc.items()})
    loss = (
        w.w7 * terms["S_last"]
        + w.w8 * terms["S_prev"]
        + w.w9 * terms["tgm"]
        + w.w10 * terms["alpha"]
        + w.w11 * terms["proposal"]
        + w.w12 * terms["utility"]
        + w.w13 * terms["dtmp"]
        + w.w14 * terms["localmean"]
        + w.w15 * terms["drift"]
    )
    terms.update({k: mean(v) for k, v in parts.items()})
    return loss, {k: v.detach() for k, v in terms.items()}, state.detach(), preds


# ------------------------------------------------------------------ metrics


def depth_metrics(
    log_d: torch.Tensor, valid: torch.Tensor, depth_gt: torch.Tensor, gt_valid: torch.Tensor
) -> tuple[float, float, int]:
    """Sums over frames of per-frame AbsRel and δ1 (Eq. 16) on valid output ∩ reference, and the frame count."""
    m = valid & gt_valid & (depth_gt > 0)
    d, g = torch.exp(log_d), depth_gt
    ar, d1, n = 0.0, 0.0, 0
    for b in range(d.shape[0]):
        mb = m[b]
        if mb.sum() == 0:
            continue
        db, gb = d[b][mb], g[b][mb]
        ar += float(((db - gb).abs() / gb).mean())
        d1 += float((torch.maximum(db / gb, gb / db) < 1.25).float().mean())
        n += 1
    return ar, d1, n


@torch.no_grad()
def evaluate(stage: int, model: RideCalibrator, ds: ClipDataset, config: TrainConfig) -> dict[str, float]:
    """Validation AbsRel / δ1 of the stage's depth (stage 3: every frame, state carried; also the unweighted TGM)."""
    model.eval()
    ar = d1 = 0.0
    n = 0
    tgm, ntgm = 0.0, 0
    state = None
    for idx, reset in epoch_batches(
        stage, ds, replace(config, steps_per_epoch=config.val_max_batches), 0, shuffle=False
    ):
        batch = _collate(ds, idx)
        if stage == 3:
            B, _, _, H, W = batch["image"].shape
            if reset or state is None:
                state = model.init_state(B, H, W)
            _, terms, state, preds = stage3_chunk(model, batch, state, config.weights)
            tgm += float(terms["tgm"])
            ntgm += 1
            for t, (ld, v) in enumerate(preds):
                a, b, k = depth_metrics(ld, v, batch["depth_gt"][:, t], batch["depth_valid"][:, t])
                ar, d1, n = ar + a, d1 + b, n + k
        else:
            fn = stage1_loss if stage == 1 else stage2_loss
            _, _, (ld, v) = fn(model, batch, config.weights)
            a, b, k = depth_metrics(ld, v, batch["depth_gt"][:, -1], batch["depth_valid"][:, -1])
            ar, d1, n = ar + a, d1 + b, n + k
    out = {"abs_rel": ar / max(n, 1), "delta1": d1 / max(n, 1), "frames": n}
    if stage == 3:
        out["tgm"] = tgm / max(ntgm, 1)
    return out


# ------------------------------------------------------------------ the loop


def _read_log(path: Path) -> list:
    if path.is_file():
        try:
            return json.loads(path.read_text())["epochs"]
        except (ValueError, KeyError):
            log.warning("ignoring unreadable %s", path)
    return []


def _write_log(path: Path, entries: list, config: TrainConfig) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"train_config": _jsonable(asdict(config)), "epochs": entries}, indent=1))
    tmp.replace(path)


def train_stage(
    stage: int,
    model: RideCalibrator,
    config: TrainConfig,
    out_dir: Path,
    roots: dict[str, list[Path]],
    *,
    resume: bool = False,
) -> dict:
    """Train one stage in place on ``model``; returns {"checkpoint", "metrics", "steps", "sec_per_step"}."""
    torch.manual_seed(config.seed + stage)
    params = set_trainable(model, stage)
    opt = torch.optim.AdamW(params, lr=config.lr, weight_decay=config.weight_decay)
    ds = make_dataset(stage, roots["train"], config, seed=config.seed)
    # Validation on clean clips for every stage, so the stages' numbers compare like for like.
    vds = make_dataset(stage, roots["val"], config, seed=config.seed + 10_000, cases=False)
    log_path, resume_path = out_dir / "train_log.json", out_dir / "resume.pt"
    entries = _read_log(log_path)
    epoch = epoch_step = step = 0
    state: CalibratorState | None = None
    if resume and resume_path.is_file():
        ck = read_checkpoint(resume_path)
        if ck["stage"] == stage:
            if train_config_from_dict(ck["train_config"]) != config:
                raise ConfigError(f"{resume_path}: saved with a different TrainConfig; resume with the same one")
            model.load_state_dict(ck["state_dict"], strict=True)
            opt.load_state_dict(ck["optimizer"])
            epoch, epoch_step, step = int(ck["epoch"]), int(ck["epoch_step"]), int(ck["step"])
            entries = list(ck["log"])
            if ck.get("tbptt_state") is not None:
                state = CalibratorState(**ck["tbptt_state"])
            log.info("stage %d: resuming at epoch %d, step %d", stage, epoch, step)
    w = config.weights
    metrics: dict = {}
    t_steps, n_timed = 0.0, 0

    def save_resume(e, es):
        save_checkpoint(
            make_checkpoint(
                model,
                config,
                stage,
                metrics,
                optimizer=opt.state_dict(),
                epoch=e,
                epoch_step=es,
                step=step,
                log=entries,
                tbptt_state=None if state is None else state.tensors(),
            ),
            resume_path,
        )

    for e in range(epoch, config.epochs[stage - 1]):
        ds.set_epoch(e)
        batches = epoch_batches(stage, ds, config, e)
        start = epoch_step if e == epoch else 0
        sums: dict[str, float] = {}
        n = 0
        t0 = time.perf_counter()
        model.train()
        bar = tqdm(batches[start:], desc=f"stage {stage} epoch {e + 1}/{config.epochs[stage - 1]}", leave=False)
        for k, (idx, reset) in enumerate(bar, start=start):
            ts = time.perf_counter()
            batch = _collate(ds, idx)
            if stage == 3:
                B, _, _, H, W = batch["image"].shape
                if reset or state is None:
                    state = model.init_state(B, H, W)
                loss, terms, state, _ = stage3_chunk(model, batch, state.detach(), w)
            else:
                loss, terms, _ = (stage1_loss if stage == 1 else stage2_loss)(model, batch, w)
            opt.zero_grad(set_to_none=True)
            if loss.requires_grad:
                loss.backward()
                opt.step()
            step += 1
            t_steps += time.perf_counter() - ts
            n_timed += 1
            n += 1
            for kk, v in {"loss": loss.detach(), **terms}.items():
                sums[kk] = sums.get(kk, 0.0) + float(v)
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
            if step % config.checkpoint_every == 0:
                save_resume(e, k + 1)
        val = evaluate(stage, model, vds, config)
        entry = {
            "stage": stage,
            "epoch": e,
            "steps": n,
            "step": step,
            "seconds": time.perf_counter() - t0,
            "train": {k: v / max(n, 1) for k, v in sums.items()},
            "val": val,
        }
        entries.append(entry)
        metrics = {"val": val, "train": entry["train"]}
        log.info(
            "stage %d epoch %d: loss %.4f val AbsRel %.4f δ1 %.4f",
            stage,
            e,
            entry["train"].get("loss", 0.0),
            val["abs_rel"],
            val["delta1"],
        )
        _write_log(log_path, entries, config)
        state = None if stage != 3 else state
        save_resume(e + 1, 0)
    if not metrics:
        metrics = {"val": evaluate(stage, model, vds, config)}
    path = save_checkpoint(make_checkpoint(model, config, stage, metrics), out_dir / f"stage{stage}.pt")
    if resume_path.is_file():
        resume_path.unlink()
    return {
        "checkpoint": str(path),
        "metrics": metrics,
        "steps": step,
        "sec_per_step": t_steps / n_timed if n_timed else None,
    }


def train(
    stage: int | str,
    config: TrainConfig,
    out_dir: str | Path,
    *,
    resume: bool = False,
    init_checkpoint: str | Path | None = None,
    fresh: bool = False,
    config_override: dict | None = None,
) -> dict:
    """Run stage 1, 2, 3 or "all" (1 → 2 → 3). A later stage starts from ``init_checkpoint``,
    else from ``out_dir/stage{n−1}.pt`` when present (else from scratch, with a warning);
    ``fresh`` starts its own modules from their initialisation and ``config_override`` changes
    the checkpoint's ``INIT_OVERRIDABLE`` fields (``load_init``).
    With ``resume`` an interrupted stage continues from ``out_dir/resume.pt`` (weights,
    optimizer, epoch, step, TBPTT state) and finished stages of "all" are skipped.
    Returns {"stages": {n: {...}}, "log": path, "checkpoint": last checkpoint}."""
    if stage not in (1, 2, 3, "all"):
        raise ConfigError(f"train: stage must be 1, 2, 3 or 'all', got {stage!r}")
    torch.set_num_threads(config.threads)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    roots = sequence_roots(config)
    stages = [1, 2, 3] if stage == "all" else [int(stage)]
    result: dict = {"stages": {}, "log": str(out_dir / "train_log.json")}
    model = None
    for s in stages:
        final = out_dir / f"stage{s}.pt"
        if resume and stage == "all" and final.is_file() and not (out_dir / "resume.pt").is_file():
            model = load_checkpoint(final)
            result["stages"][s] = {"checkpoint": str(final), "skipped": True}
            continue
        if model is None:
            prev = Path(init_checkpoint) if init_checkpoint else out_dir / f"stage{s - 1}.pt"
            if s > 1 and prev.is_file():
                model = load_init(prev, s, fresh=fresh, config_override=config_override if init_checkpoint else None)
            else:
                if s > 1:
                    log.warning("stage %d starts without a stage-%d checkpoint (%s)", s, s - 1, prev)
                # the initial weights are a function of config.seed alone (torch seeds a fresh
                # process at random), so a rerun from scratch repeats the run
                torch.manual_seed(config.seed)
                model = RideCalibrator(config.model)
        result["stages"][s] = train_stage(s, model, config, out_dir, roots, resume=resume)
        result["checkpoint"] = result["stages"][s]["checkpoint"]
    if stages[-1] == 3:
        ck = read_checkpoint(out_dir / "stage3.pt")
        save_checkpoint(ck, out_dir / "calibrator.pt")
        result["checkpoint"] = str(out_dir / "calibrator.pt")
    return result


def sweep_w9(
    config: TrainConfig, values: list[float], out_dir: str | Path, *, stage2_checkpoint: str | Path, fresh: bool = False
) -> dict:
    """Choose w9 on the VALIDATION split: train stage 3 from ``stage2_checkpoint`` once per
    value (in ``out_dir/w9_<v>``) and score val AbsRel + val TGM (unweighted, nepers);
    the lowest score wins. Test seeds are never used."""
    out_dir = Path(out_dir)
    scores = {}
    for v in values:
        cfg = replace(config, weights=replace(config.weights, w9=float(v)))
        r = train(3, cfg, out_dir / f"w9_{v:g}", init_checkpoint=stage2_checkpoint, fresh=fresh)
        val = r["stages"][3]["metrics"]["val"]
        scores[float(v)] = float(val["abs_rel"] + val.get("tgm", 0.0))
    best = min(scores, key=scores.get)
    (out_dir / "w9_sweep.json").write_text(json.dumps({"scores": scores, "best": best}, indent=1))
    return {"scores": scores, "best": best}


def main_train(argv: list[str] | None = None) -> int:
    """``ride train --stage 1|2|3|all --data DIR --out DIR [--resume]`` (plus sizing options)."""
    p = argparse.ArgumentParser(prog="ride train", description="Staged training of the RIDE calibrator")
    p.add_argument("--stage", default="all", choices=["1", "2", "3", "all"])
    p.add_argument(
        "--recipe",
        default=None,
        metavar="TOML",
        help="run a whole recipe (models/recipes/ride_calibrator.toml is the shipped calibrator's): "
        "every step, then OUT/calibrator.pt with the recipe recorded in it",
    )
    p.add_argument(
        "--ship",
        action="store_true",
        help="with --recipe: install the result as the shipped calibrator (models/checkpoints/"
        "ride_calibrator.pt and its train log, the ONNX graphs in ride/artifacts/calibrator at every "
        "working size; needs the export extra)",
    )
    p.add_argument("--data", default=None, help="training data root (ride synth sequences seed_<s>/)")
    p.add_argument("--out", required=True, help="output folder (checkpoints, train_log.json)")
    p.add_argument("--resume", action="store_true")
    defaults = {f.name: f.default for f in fields(TrainConfig)}  # slots: no class-level defaults
    p.add_argument("--n-seeds", type=int, default=defaults["n_seeds"])
    p.add_argument("--n-frames", type=int, default=defaults["n_frames"])
    p.add_argument("--epochs", type=int, nargs=3, default=None, metavar=("E1", "E2", "E3"))
    p.add_argument("--steps-per-epoch", type=int, default=None)
    p.add_argument("--w9", type=float, default=None, help="TGM weight (default: LossWeights.w9)")
    p.add_argument(
        "--sweep-w9",
        type=float,
        nargs="+",
        default=None,
        help="choose w9 on the validation split (needs OUT/stage2.pt)",
    )
    p.add_argument("--init", default=None, help="checkpoint to start a later stage from")
    p.add_argument(
        "--fresh",
        action="store_true",
        help="with --init: the modules this stage trains start from their initialisation even "
        "where the checkpoint has them (retrain Stage 3 of a finished calibrator)",
    )
    p.add_argument(
        "--prior-weights",
        type=float,
        nargs=3,
        default=None,
        metavar=("SIM", "MAP", "ONNX"),
        help="prior mixture per clip: simulated, map, onnx (relative weights)",
    )
    p.add_argument("--onnx-prior", default=None, help="ONNX prior model for the onnx share (e.g. FastDepth)")
    p.add_argument(
        "--dense-slope-ridge",
        default=None,
        metavar="LAMBDA|none",
        help="densified prompts: local-linear with this ridge, or 'none' (local-constant); with "
        "--init it overrides the checkpoint's value for a stage that trains the spatial decoder",
    )
    p.add_argument(
        "--history-anchor-sigma",
        default=None,
        metavar="SIGMA|none",
        help="depth-history cue re-anchored at the current anchors with this kernel width (share "
        "of the image width), or 'none'; with --init it overrides the checkpoint's value "
        "for Stage 3",
    )
    p.add_argument(
        "--history-anchor-deadzone",
        default=None,
        metavar="TAU",
        help="its dead zone in nepers: only the anchors' contradiction beyond ±TAU is taken out "
        "(default 0: all of it); with --init it overrides the checkpoint's value for Stage 3",
    )
    p.add_argument(
        "--tgm-corr",
        default=None,
        choices=list(TGM_CORRESPONDENCES),
        help="L_TGM correspondences: the input flow (default) or the reference depth + poses",
    )
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if a.recipe:
        from models.recipe import load_recipe, run_recipe

        r = run_recipe(load_recipe(a.recipe), a.out, data_root=a.data, resume=a.resume)
        log.info("done: %s", r["checkpoint"])
        if a.ship:
            from models.recipe import ship

            for path in ship(r):
                log.info("shipped %s", path)
        return 0
    if a.data is None:
        p.error("--data is required (unless --recipe)")
    if a.ship:
        p.error("--ship needs --recipe (the shipped calibrator is a recipe's)")
    kw: dict = {"data_root": a.data, "n_seeds": a.n_seeds, "n_frames": a.n_frames, "steps_per_epoch": a.steps_per_epoch}
    if a.epochs:
        kw["epochs"] = tuple(a.epochs)
    if a.w9 is not None:
        kw["weights"] = replace(LossWeights(), w9=a.w9)
    if a.tgm_corr is not None:
        kw["tgm_correspondences"] = a.tgm_corr
    if a.prior_weights is not None:
        kw["priors"] = PriorMixConfig(weights=tuple(a.prior_weights), onnx_path=a.onnx_prior)
    override = {}
    for flag, key, none_ok in (
        ("--dense-slope-ridge", "dense_slope_ridge", True),
        ("--history-anchor-sigma", "history_anchor_sigma", True),
        ("--history-anchor-deadzone", "history_anchor_deadzone", False),
    ):
        v = getattr(a, key)
        if v is None:
            continue
        try:
            override[key] = None if none_ok and v == "none" else float(v)
        except ValueError:
            want = "a number or 'none'" if none_ok else "a number"
            raise ConfigError(f"ride train {flag}: expected {want}, got {v!r}") from None
    if override:
        kw["model"] = CalibratorConfig(**override)
    cfg = TrainConfig(**kw)
    if a.sweep_w9:
        r = sweep_w9(
            cfg,
            a.sweep_w9,
            Path(a.out) / "w9_sweep",
            stage2_checkpoint=a.init or Path(a.out) / "stage2.pt",
            fresh=a.fresh,
        )
        log.info("w9 sweep: %s", r)
        return 0
    stage = "all" if a.stage == "all" else int(a.stage)
    if a.fresh and not a.init:
        raise ConfigError("ride train --fresh needs --init (the checkpoint whose frozen modules to keep)")
    r = train(
        stage, cfg, a.out, resume=a.resume, init_checkpoint=a.init, fresh=a.fresh, config_override=override or None
    )
    log.info("done: %s", r.get("checkpoint"))
    return 0


__all__ = [
    "FORMAT_VERSION",
    "TrainConfig",
    "config_hash",
    "depth_metrics",
    "derive_checkpoint",
    "epoch_batches",
    "evaluate",
    "load_checkpoint",
    "main_train",
    "make_checkpoint",
    "make_dataset",
    "read_checkpoint",
    "save_checkpoint",
    "sequence_roots",
    "set_trainable",
    "stage1_loss",
    "stage2_loss",
    "stage3_chunk",
    "sweep_w9",
    "train",
    "train_config_from_dict",
    "train_stage",
]
