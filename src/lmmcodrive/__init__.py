"""lmmcodrive: cooperative driving of an AMoD fleet with a large multimodal model."""

__version__ = "0.1.0"
