"""trocarpose.detect"""
