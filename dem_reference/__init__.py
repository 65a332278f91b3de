"""Built-in DEM of steady chute flow and coarse graining. Work in progress: see issues 3 and 4."""

__all__: list[str] = []
