"""Small pure-Python pieces shared by the capture agent and the depth server.

Only numpy (and Pillow/scipy for the sample scene) — never torch — so the agent can import it on a
single-board computer. Holds the thin-lens camera description, input validation, energy
normalisation and the shipped sample RGB-D frame.
"""
