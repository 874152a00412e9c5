"""piezo_opt: model-free RBF feedforward design for piezo stages."""
