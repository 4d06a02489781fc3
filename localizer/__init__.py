"""The paper's weakly-supervised ground-to-satellite registration (ECCV 2024, Shi et al.)."""
