"""The world: ground truth, exact unicycle integration, and the channel that delivers observations."""
