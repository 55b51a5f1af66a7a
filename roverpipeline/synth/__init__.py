"""Synthetic Chandrayaan-3 NavCam data: rendered scenes written as real-looking archive drops."""
