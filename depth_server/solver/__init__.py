"""The solve: the defocus cost volume (:mod:`.cost_volume`), the optimisation through the forward model
(:mod:`.solve`) and a scene read, solved and scored (:mod:`.scene_solve`)."""
