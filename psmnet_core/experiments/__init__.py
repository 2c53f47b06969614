"""The experiment tools: training, evaluation with its pictures and curves, the demo pair."""
