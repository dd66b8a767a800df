"""trocarpose.datasets"""
