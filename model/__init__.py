"""The RICL-VLA: encoders, FAST tokenizer, transformer, action interpolation, training."""
