"""What the tests, the benches and the scripts share to drive hdqn from outside.

They are not part of a run; they live in the package so that bench/ and scripts/ need nothing
from tests/, and so that a benchmark starts processes and builds messages the way the tests do.
"""
