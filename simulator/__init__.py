"""The six-tank aircraft fuel-transfer plant: parameters, faults, reward and the Gymnasium environment."""
