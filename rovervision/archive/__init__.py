"""Reading archive drops: product labels of each mission, their checks, and stereo pairing.

Pure functions over bytes: the caller (tasks/ingest.py) lists and reads the drop through
whatever store it lives in and hands this package the bytes of each file.
"""
