"""sbi_grasp/sim."""
