"""trocarpose.evaluate"""
