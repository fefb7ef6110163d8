"""Object geometry, in NumPy outside ``jit`` except where noted.

``mesh`` (bundled YCB objects and mesh files as :class:`~jaxgws.geometry.mesh.ObjectMesh`),
``sampling`` (seeded candidate-grasp samplers), ``rays`` (the samplers' ray caster) and
``surface`` (closest points and normals on a mesh in JAX, for synthesis). Nothing is imported
here: the command line loads only what a command needs.
"""
