"""trocarpose.trocar"""
