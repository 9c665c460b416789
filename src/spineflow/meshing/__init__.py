"""Label map -> one closed marching-cubes surface per structure, in world mm."""
