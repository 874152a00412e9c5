"""Training of the RBF network: offline NLP (IPOPT), gradient descent, datasets."""
