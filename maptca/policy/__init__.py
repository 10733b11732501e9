"""The TCA policy (paper section II.C): its config, the network, and the features it reads."""
