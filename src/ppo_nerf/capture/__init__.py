"""Real captures to datasets: photos or a video -> COLMAP poses -> an instant-ngp folder (`ppo-nerf process-data`)."""
