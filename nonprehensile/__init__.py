"""nonprehensile: one PPO policy that catches, stabilizes, carries and throws back a ball with a KUKA
LBR iiwa and a flat tray, simulated on NVIDIA Warp and Newton."""

__version__ = "0.1.0"
