"""trocarpose.track"""
