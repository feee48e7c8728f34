task: demo
prompt: café au lait
