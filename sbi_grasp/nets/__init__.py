"""sbi_grasp/nets."""
