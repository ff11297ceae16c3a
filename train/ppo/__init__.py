"""brax's PPO on the continuous-action blimp: `python -m train.ppo`. The trainer (`trainer`) and
how `BlimpEnv` meets brax's trainer (`brax_env`)."""
