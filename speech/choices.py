"""The names a user picks from on the command line: denoising front ends and recognition engines.

Kept apart from the modules that implement them so that building a parser (``rtctl listen --help``,
``rtctl recognize --help``) imports no signal processing or network code.
"""

FRONT_ENDS = ("raw", "spectral", "bp", "fusion", "enhancer")
ENGINES = ("neural", "pocketsphinx", "both", "embedding")
