"""Planning: CEM and MPC as pure functions over a world-model Protocol."""
