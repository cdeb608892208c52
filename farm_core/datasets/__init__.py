"""Synchronisation, dataset building per policy variant, the training dataset, LeRobot export."""
