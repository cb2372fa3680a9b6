"""cbl_core: the project's small core library."""
