"""Running nodes: composition, the bus-free simulation, the launcher, the engine, results."""
