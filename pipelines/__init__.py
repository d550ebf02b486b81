"""Stages: find inputs, run the library over them, write outputs atomically with a record."""
