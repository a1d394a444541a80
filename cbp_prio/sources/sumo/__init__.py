"""SUMO scene generator: seed-derived networks and demand, libsumo simulation, ego-centred scene cutting."""
