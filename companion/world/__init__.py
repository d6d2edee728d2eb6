"""The world a mission flies in: the mission model and its files, geodesy, geometry and the exact reference path."""
