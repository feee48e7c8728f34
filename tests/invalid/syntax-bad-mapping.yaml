task: demo
robot: : :
