"""safety package of the seed implantation robot service."""
