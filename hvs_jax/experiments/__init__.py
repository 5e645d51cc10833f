"""The paper's experiments (Sec. 3), as batched pure functions over rollouts."""
