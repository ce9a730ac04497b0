"""What a solve leaves: the result folder (:mod:`.results`), its report (:mod:`.report`) and exports
(:mod:`.export`)."""
