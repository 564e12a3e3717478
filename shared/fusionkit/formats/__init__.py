"""Readers and writers of file formats: BVH, recordings, NTU RGB+D skeletons."""
