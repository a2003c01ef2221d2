"""Input and output: figures of membranes (meshes are exported by Membrane.to_trimesh)."""
