"""The command-line half shared by the three tools: argument types and the one-line failure (:mod:`.args`),
progress bars (:mod:`.progress`) and the solve options as flags (:mod:`.solve_flags`)."""
