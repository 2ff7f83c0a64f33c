"""sbi_grasp."""
