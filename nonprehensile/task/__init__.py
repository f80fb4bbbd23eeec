"""The task as an env: ``Env`` (reset / step on N worlds, its kernels in ``nonprehensile.kernels``), the VecEnv
contract training keeps, and the NumPy reference of the observation and the throw's judgement."""
