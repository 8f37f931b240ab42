"""The paper's two examples reproduced: plants, runs, figures (``malc paper``).

- ``plants``: the true plants, integrated by fixed-step RK4 several steps per control period.
- ``examples``: Example 1 (linear time-varying plant, MAC and Arimoto laws) and Example 2 (the
  two-link arm under the runtime's own ``mac`` learner, pure feedforward, horizontal plane).
- ``figures``: PNGs in the manner of the paper's Figs. 1, 2 and 4, and the error per iteration.
"""
