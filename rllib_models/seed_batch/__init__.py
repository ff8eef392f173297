"""Seeds batched into one learner: N seeds of one experiment trained in one process as one
batched computation (stacked parameters [N, ...], one ``torch.func.vmap``-ed update), each
seed computing what it would alone. The modules, bottom up:

* ``stacked``: N modules with stacked parameters, each module still usable on its own;
* ``adam``: Adam over stacked parameters, per-seed masks and step counts;
* ``update``: the SAC, L_rec and LLE z-loop updates of all seeds at once;
* ``vector_env``: the seeds' envs stepped in lockstep, as RLlib's env runner steps each;
* ``algorithm``: ``SeedBatchSAC``, the protocol (warm-up, cycles, LLE schedule) for all seeds.
"""
