"""The novelty score's constants (``clare.continual.routing`` computes the score).

Torch-free, so what only reads a score (the service's act responses, its dashboard, the benchmarks'
labels) does not load the model's code with them."""

NOVELTY_Z = 20.0  # the z-score at which novelty is 0.5 where a configuration does not set its own
NOVELTY_THRESHOLD = 0.5  # the score at which an input is flagged novel: z = novelty_z
# How far (in the instruction layer's input space) an instruction lies from the frames' stage's where a
# configuration does not set its own; None leaves the instruction out (the score of the frames alone).
INSTRUCTION_DISTANCE: float | None = None
