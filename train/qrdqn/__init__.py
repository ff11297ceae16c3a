"""QR-DQN, ours, in Flax: `python -m train.qrdqn`. The trainer (`trainer`), its flags (`config`),
the network, loss, replay buffer, exploration and the host loop of a chunked run."""
