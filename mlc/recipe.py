"""The pipeline's measured defaults as plain values: the library builds its configurations from them and the command
line shows them, without importing torch to start (architecture section 5)."""

from __future__ import annotations

# mlc adapt's fine-tuning recipe (mlc.training.self_training.ADAPT_RECIPE). Epochs: 10 against 6 (part default_adapt).
# Measured in docs/experiments/adaptation.md, "Adaptation that pays off" (40 rooms x 6 views and 16 x 24, 3 dev seeds).
# Learning rate (part regimes): the label-free pick over 5e-5, 1e-4 and 3e-4 was a 3e-4 checkpoint in all six, and 3e-4
# alone gained as much held-out 2D IoU on average as any rate (sparse +13.8, tied with 1e-4; dense +18.0; the official
# 5e-5: +12.7 and +15.9). Aggregate and loss (parts ablations and recipes): the mode beat the median and plain L1 the
# uncertainty-weighted WBC in every seed at lr 1e-4, and at 3e-4 mode + L1 gained +21.7 / +14.7 / +23.7 points on
# held-out rooms of sparse captures (median + WBC: +15.9 / +9.6 / +15.9) and +18.6 / +18.6 / +27.1 on dense ones (+18.9
# / +11.7 / +23.5); the ray-cast labels with WBC came second (+19.7 / +12.3 / +23.0 and +23.7 / +16.7 / +26.3).
ADAPT_EPOCHS = 10
ADAPT_BATCH_SIZE = 5
ADAPT_LEARNING_RATE = 3e-4
ADAPT_AGGREGATE = "mode"
ADAPT_LOSS = "l1"
ADAPT_ANCHOR_DECAY = 0.0
# The consensus whose votes, with each frame's own walls, make a room's footprint (mlc adapt's layouts, mlc predict;
# measured: mlc.footprints).
LAYOUT_AGGREGATE = "median"
