"""A checkpoint with the same weights and an inference-time config change (models.train.derive_checkpoint).

    .venv/bin/python docs/scripts/derive_checkpoint.py SRC OUT --dense-slope-ridge 0.001

The shipped calibrator (docs/training.md, "Ninth run") is the seventh run's weights with the
local-linear densified prompts, made by this command from the seventh run's checkpoint
(`git show 9382be6:models/checkpoints/ride_calibrator.pt`).
"""

import argparse

from models.train import derive_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("src")
    ap.add_argument("out")
    ap.add_argument("--dense-slope-ridge", required=True, help="a number > 0, or 'none' (local-constant)")
    a = ap.parse_args()
    ridge = None if a.dense_slope_ridge == "none" else float(a.dense_slope_ridge)
    print(derive_checkpoint(a.src, a.out, dense_slope_ridge=ridge))


if __name__ == "__main__":
    main()
