"""Helpers the tests share: scenes and references, server processes, attack tools, browsers, tiny models."""
