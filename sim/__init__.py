"""Plant models, scenarios and plant servers for simulation and hardware-in-the-loop."""
