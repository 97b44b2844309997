"""Every rerun call lives here."""
