"""Command-line tools: build_hankel, deepc_tune, deepc_demo."""
