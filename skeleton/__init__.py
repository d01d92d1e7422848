"""skeleton package."""
