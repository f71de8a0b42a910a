"""Simulated manipulation environments: tasks, scripted experts, success checks, cameras."""
