"""Quality metrics per structure and mesh variant, and their flags."""
