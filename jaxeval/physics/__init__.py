"""Physics for D3 stability: mass model, canonical padded MJX models, hull candidates, rollouts, tilt loss."""
