"""Training driver of ArticuSurDepth on articu_ops: networks, objective, training, evaluation."""
