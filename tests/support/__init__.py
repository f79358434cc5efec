"""Test helpers: a fake TMCL peer on a pty."""
