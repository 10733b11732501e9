"""The paper's baselines: the LH teleoperation demos, the hand-written rewards, and how TCA and DA-MAT use them."""
