"""The MuJoCo Franka simulation, task suite, experts, demo collection and evaluation."""
