//! Driving workers: rollouts with the frozen V+M, evaluation and the one-process pipeline (not written yet: see issue 5).
