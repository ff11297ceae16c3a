"""What runs on the blimp's own computer, with numpy alone: the policy file's reader and forward
passes (`policy`), its contract, the observation layout and memory, the actuation record, the numpy
PID and the onboard loop (`loop.OnboardController`). Nothing here imports JAX or the other parts of
blimpjax, so this folder can be copied onto a robot (README, "On a robot")."""
