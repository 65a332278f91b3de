"""1D depth-resolved finite-element chute-flow solver (scikit-fem). Work in progress: see issue 5."""

__all__: list[str] = []
