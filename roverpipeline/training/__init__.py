"""Training and scoring tooling: the detector and the distance networks (not pipeline stages)."""
