"""tse-fb: closed-loop endpoint-feedback control with state estimation for the Triple Scissor Extender."""
__version__ = "0.1.0"
