"""The evaluation harness: the benchmark's ManiSkill scenes driven over HTTP against the
planner's ``/act``, as a robot would drive the stack.

- :mod:`harness.sim`: the simulated robot client (one scene, a few seeds).
- :mod:`harness.evaluate`: N seeds of every scene, scored by the scenes' own predicates.
- :mod:`harness.compare`: two evaluations paired on their shared seeds.
- :mod:`harness.records`: a run's episodes as one compressed JSON-lines file.

It needs the simulator (mani-skill) and the main package beside the light client
(:mod:`clients`), which needs neither, as a robot needs neither.
"""
