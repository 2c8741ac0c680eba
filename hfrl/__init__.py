"""hfrl: a reimplementation of *hyperFastRL* (hypernetwork RL for the parametric Kuramoto–Sivashinsky equation).

Layers, each importing only those above it in this list:

``hfrl.physics``
    the KS solver (ETDRK4), the batched control environment of cases 1–3 and the classical baselines (§2.1–2.2);
``hfrl.agents``
    hypernetwork encoders (MLP, Fourier, KAN), generated-weight heads, the agents and the critic losses (§2.3);
``hfrl.training``
    the configuration (Table 4), replay, normalisers, symmetry, the trainer (Algorithm 1) and fine-tuning;
``hfrl.experiments``
    profiles, the run store, the evaluation protocol (§2.5), single runs and sweeps (local, process, SLURM);
``hfrl.analysis``
    diagnostics beyond the tables: phases, hand-over, fixed points, planner, wide tests, statistics, compare;
``hfrl.plots``
    the notebooks' figures and tables.

``hfrl.nbio`` lets papermill run the jupytext notebooks; ``python -m hfrl`` is the command line.
"""

__version__ = "0.1.0"

try:  # gymnasium is a dependency, but a bare GPU machine running only the core may lack it
    import gymnasium
except ImportError:  # pragma: no cover
    gymnasium = None
if gymnasium is not None and "hfrl/KSControl-v0" not in gymnasium.registry:
    # registered here, without importing the env (and torch) until gymnasium.make builds one
    gymnasium.register(id="hfrl/KSControl-v0", entry_point="hfrl.physics.gym_env:KSControlGymEnv",
                       vector_entry_point="hfrl.physics.gym_env:make_vector_env")
