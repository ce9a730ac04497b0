"""Evaluation of metric depth against a reference depth map."""
