"""Reference implementations the tests check the library against (checkout only, not
installed): `numpy_ref`, the 2-link NCLPTC loop in plain NumPy."""
