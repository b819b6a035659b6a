"""ONNX export of the learned modules (ARCHITECTURE.md §2): torch code, never imported by ``ride/``
at import time. ``export.prior_hf``: a Hugging Face Depth Anything checkpoint → an ``onnx:`` prior."""
