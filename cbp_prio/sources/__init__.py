"""Scene sources: the SUMO scene generator (`cbp_prio.sources.sumo`) and the Argoverse 2 loader."""
