"""Everything RLlib-specific of SAC-LLE: RL modules, learners, the algorithm and its data path,
connectors, the replay buffer with temporal neighbours, and the pure torch functions (SAC
losses and update, the LLE mathematics) that the learners and ``benchmarks/`` share.

Never imports ``lle_service`` (docs/design.md "Layers")."""
