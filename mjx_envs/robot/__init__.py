"""The Franka Panda robot: published parameters (`panda_params`), the MjSpec builder (`panda`) and
minimal robot-only scenes for tests and benchmarks (`scene`)."""
