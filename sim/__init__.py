"""Simulation side of geongrasp: objects, sensors, CoACD decomposition, MuJoCo scenes, hands, trials."""
