"""GPU depth server: optics (thin lens, PSFs, defocus forward model), solver, evaluation and service.

Importing the package itself is cheap; torch is imported by the submodules that need it.
"""
