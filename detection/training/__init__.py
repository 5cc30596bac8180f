"""Building the detection runtime: datasets rendered from the simulator, training, reproduce, the bench."""
