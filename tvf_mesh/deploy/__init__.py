"""Deployments: the plan (services, addresses, Zenoh configurations, docker-compose), mutual TLS
certificates and the router's access control, the network-namespace lab and its packet queue,
and experiment grids over delay and loss.

May import: every package below the CLI (level 6).
"""
