"""CLARE: continual learning for vision-language-action policies, as a torch library.

This package never imports ``service`` or ``worker``: it is usable on its own, in a notebook or a
training script, without a database or a web server.
"""

__version__ = "0.2.0"
