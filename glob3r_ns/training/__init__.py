"""Training the Glob3R matching head on frozen Pi3X: ground truth, losses, data, trainer."""
