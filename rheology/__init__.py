"""Constitutive models of dense granular flow (Weinhart et al. 2013). Work in progress: see issue 2."""

__all__: list[str] = []
