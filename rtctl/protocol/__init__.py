"""What every process of the system agrees on: the command language, the plan, the payload schemas,
the bus (keys, roles, settings, logging in) and the base of every config section.

Nothing here imports another module of the project, so every package can build on it.
"""
