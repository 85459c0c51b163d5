"""Importers of public cooperative-perception datasets into the project's bag layout."""
