"""data_gen: the Embree data generator (scenes, ray casting, references, dataset files, the demo report, the CLI)."""

__all__ = []
