"""mcapprog's data side: Mobile ALOHA → MCAP conversion, rules, annotation."""

__version__ = "0.2.0"
