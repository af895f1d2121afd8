"""The simulated stage: reference model, FMU build, controllers and the HIL loop."""
