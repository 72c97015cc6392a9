"""Reading and writing: scene bundles, input sequences (RGB-D folders, TUM, video, images)."""
