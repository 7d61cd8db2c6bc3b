"""What every coupling scheme's run is watched by: the observers (libcosim's observer pattern).

A scheme hands its rows to the observers block by block (``Block``); the observers record
(``StepRecorder``, ``TimeRecorder``), take the extrema over every step (``Extrema``), stop a
runaway run (``DivergenceGuard``) and report progress (``ProgressReporter``). They are the same
for every scheme, so every scheme applies the same policies.
"""
