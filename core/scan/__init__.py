"""Scans in: file formats (io), dataset layouts (layouts), the registered body (registration),
distance queries (distance). Import the submodules: only io and layouts' readers are light,
registration and distance pull in torch."""
