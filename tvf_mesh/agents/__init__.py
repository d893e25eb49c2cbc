"""Networked processes: leader, followers, recorder, router and the local launcher."""
