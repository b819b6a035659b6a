"""Shared pieces for the ONNX artifacts the core serves: their file hash, and one way to open an
onnxruntime session for them: providers chosen explicitly and
checked against what onnxruntime actually enabled (no silent CPU fallback), intra-op threads
set, inter-op 1, sequential execution. onnxruntime is imported here, on first use."""

from __future__ import annotations

import hashlib
from pathlib import Path

from ride.errors import ModelUnavailableError


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file, read in 1 MiB chunks (artifacts and their manifests/sidecars)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def no_spinning(opts) -> None:
    """Intra-op worker threads sleep between runs instead of spinning: a replica runs several
    sessions and other stages beside each graph, and a spinning pool burns the cores they need."""
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")


def open_session(onnx_path: Path, providers: tuple[str, ...], intra_op_threads: int):
    """An InferenceSession for ``onnx_path``; ModelUnavailableError naming the problem otherwise
    (onnxruntime missing, a provider unavailable or not enabled, a graph it cannot load).
    ``intra_op_threads`` 0 = onnxruntime's default."""
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise ModelUnavailableError(f"onnxruntime is not installed ({e}); it serves {onnx_path}") from None
    available = ort.get_available_providers()
    missing = [p for p in providers if p not in available]
    if missing:
        raise ModelUnavailableError(
            f"onnxruntime provider(s) {missing} unavailable for {onnx_path} (available: {available})"
        )
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = intra_op_threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    no_spinning(opts)
    try:
        sess = ort.InferenceSession(str(onnx_path), sess_options=opts, providers=list(providers))
    except Exception as e:  # onnxruntime raises its own pybind exception types
        raise ModelUnavailableError(f"{onnx_path} cannot be loaded by onnxruntime: {e}") from None
    active = sess.get_providers()
    lost = [p for p in providers if p not in active]
    if lost:
        raise ModelUnavailableError(
            f"onnxruntime did not enable {lost} for {onnx_path} (active: {active}); refusing to fall back"
        )
    return sess
