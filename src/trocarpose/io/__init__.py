"""trocarpose.io"""
