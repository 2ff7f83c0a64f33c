"""sbi_grasp/data."""
