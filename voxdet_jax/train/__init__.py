"""Pure train / eval steps, sharding over a device Mesh, optimiser and schedule, checkpoints, the loop."""
