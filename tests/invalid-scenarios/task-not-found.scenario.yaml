task: nowhere.yaml
