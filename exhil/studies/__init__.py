"""Studies: tuning, the paper's comparison, the plant's linearisation, accuracy and validation."""
