"""Training the TCA policy: behavior cloning on LH_demo, then DA-PPO on R_LLM in parallel envs."""
