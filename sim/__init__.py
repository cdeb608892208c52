"""MuJoCo simulation of the FARM rig: models, the simulated devices, the three tasks, scripted experts."""
