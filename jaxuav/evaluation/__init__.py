"""Evaluation of trained policies: restoring one from a checkpoint (`restore`), recorded
episodes and their summaries (`report`), and figures (`plots`)."""
